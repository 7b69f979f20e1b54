# Default config of the NEO-3DF segment-alignment experiment (merged over runs/neo3df/experiment.py:Neo3dfConfig).
# 10 cases from the mean face (identity unknown): the model's own faces clean / blurred / parser-noised,
# faces outside the model's span (asymmetric ARAP edits) and outside its family (smooth 3D warps);
# identity, then parts, then both; every case also scored from a camera no fit saw.
cases: 10
target_kinds: [clean, blur, noise, edited, warped]
views: [front]
losses: {soft_iou: 1.0}
joint_losses: {fuzzy_iou: 1.0}  # stages 3-4: unbiased where render = target (see the dataclass)
match_target_blur: true  # renders as soft as each target view's borders
identity_steps: 30
parts_steps: 30
joint_steps: 120
prior_joint: [1.0, 0.1]  # the priors let go to 10 % over stage 3 (see the dataclass)
local_steps: 30
starts: 1
lr: 0.1
res: 224
coarse_res: 112
spp: 2
boundary: edge
sppp: 1
eval_spp: 16
