# Default config of the LeGO experiment (merged over runs/lego/experiment.py:LegoConfig; every key
# is documented by `drlab run lego --help`). 64 px per rig level; 300 D_T steps (the seed's 2,000
# are in runs/lego/full.yaml).
style: no_nose
steps: 300
lr: 3.0e-5
lr_end: 1.0e-5
losses:
  lego_vert: 80.0
  lego_geo: 2.0e-3
  lego_in: 6.0e-3
  lego_across: 6.0e-3
  lego_style: 4.0e-3
style_variant: ours
res_part: 64
res_closeup: 64
res_full: 64
render_every: 1
