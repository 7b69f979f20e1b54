# Default config of the LeGO experiment (merged over runs/lego/experiment.py:LegoConfig; every key
# is documented by `drlab run lego --help`). 150 D_T steps at 64 px per view, every step
# rendered; the seed's 2,000-step schedule is runs/lego/full.yaml.
style: no_nose
steps: 150
finetune: output_head
lr: 1.0e-3
lr_end: 3.3e-4
code_lr_scale: 0.01
# D_T changes only where the exemplar pair differs (docs/lego.md: the losses' gradients spread
# over the whole face, their steps confined to the style's support lower the held-out error)
support_mask: 0.05
# the shared displacement in vertex space, where L_vert is diagonal, at 4x lr so the exemplar's
# large displacements (0.1-0.2) are reached in 150 steps (docs/lego.md)
shared_space: vertex
shared_lr_scale: 4.0
# after the last step, the exemplar's remaining residual is added to that shared displacement, so
# D_T(z_ex) meets the exemplar exactly and LeGO differs from transfer only by what the
# code-dependent weights learned (docs/lego.md, stop 28; chosen on held-out seed 77)
exemplar_projection: true
# (code_anchor=true as well, where the vertex loss alone gives transfer exactly, tied on seed 77,
# 0.0001471 vs 0.0001472, and was worse on seed 2026, 0.0018223 vs 0.0018183: off; docs/lego.md)
adam_eps: 1.0e-8
# the seed's weights but L_vert 4x (80 -> 320): with the steps confined and the shared part in
# vertex space, the exemplar's residual is set by L_vert against the sampled-code terms
# (docs/lego.md, stop 24)
losses:
  lego_vert: 320.0
  lego_geo: 2.0e-3
  lego_in: 6.0e-4
  lego_across: 6.0e-4
  lego_style: 4.0e-3
style_variant: ours
res_part: 64
res_closeup: 64
res_full: 64
render_every: 1
