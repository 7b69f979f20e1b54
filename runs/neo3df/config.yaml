# Default config of the NEO-3DF segment-alignment experiment (merged over runs/neo3df/experiment.py:Neo3dfConfig).
# 6 cases (clean, blurred and parser-noised targets), 40 Adam steps each on the 10 part offsets.
cases: 6
target_kinds: [clean, blur, noise]
steps: 40
lr: 0.005
res: 224
coarse_res: 112
coarse_frac: 0.6
spp: 2
sppp: 1
eval_spp: 16
blur_start: 3.0
blur_end: 0.5
anchor_radius: 0.25
target_blur_px: 1.5
target_noise: 0.2
