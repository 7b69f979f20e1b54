# Default config of the LeGO experiment (merged over runs/lego/experiment.py:LegoConfig).
# 64 px per rig level (the bench measures 128 px); see runs/lego/experiment.py for the reasons of each choice.
style: nose_chin
steps: 150
lr: 3.0e-5
lr_end: 1.0e-5
finetune: modulation
w_vert: 80.0
w_geo: 2.0e-3
w_in: 6.0e-3
w_across: 6.0e-3
w_style: 4.0e-3
style_variant: ours
res_part: 64
res_closeup: 64
res_full: 64
width: 256
hidden_layers: 1
pretrain_seconds: 60.0
render_every: 2
