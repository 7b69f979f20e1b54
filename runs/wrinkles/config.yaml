# Default config of the wrinkles experiment (merged over runs/wrinkles/experiment.py:WrinklesConfig;
# `drlab run wrinkles --help` documents every key). Sized for <= 15 minutes on 2 CPU cores once
# the build is cached; the first build (database, regressor, generator) is reported apart.
# `quick=true` shrinks everything (tiny build) for tests; runs/wrinkles/full.yaml is the full
# configuration (more targets, light refinement, PSO at 400 evaluations as the goal reference).
size: 128
spp: 4
n_lights: 4
rig_spp: 8
refine: false
refine_iters: 2
fit_lights: 2
ps_modes: [bump, geometry]
families: [simulator, other, hatch]
n_targets: 4
target_mode: geometry
target_size: 256
budget: 100
popsize: 10
methods: [pso, regressor, generator_fit, regressor_generator_fit, nearest_neighbour]
losses: {texture: 1.0, shading_mse: 0.01}
lr: 0.04
adam_betas: [0.5, 0.9]
prior_weight: 0.05
nn_entries: 1000
# The build is the full one (5,000 maps; 4,000-step regressor; G's trails from 800 draws): with
# 2,000 maps G's maps did not pass the texture-statistics test (0.1185 and, with these trail
# settings, 0.1157 vs the simulator's seed-to-seed 0.1116), so default and full runs share it.
build:
  database: {n_maps: 5000, size: 128, seed: 7, levels: 2, workers: 2}
  regressor: {width: 8, steps: 4000}
  generator: {param_samples: 800, steps: 4000, test_params: 48}
checks: 10
polish: 0.3
