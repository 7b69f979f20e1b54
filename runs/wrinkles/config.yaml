# Default config of the wrinkles experiment (merged over runs/wrinkles/experiment.py:WrinklesConfig;
# `drlab run wrinkles --help` documents every key). Sized for <= 15 minutes on 2 CPU cores once
# the build is cached; the first build (database, regressor, generator) is reported apart.
# `quick=true` shrinks everything (tiny build) for tests; runs/wrinkles/full.yaml is the full
# configuration (5,000-map database, PSO at 400 evaluations as the goal reference).
size: 128
spp: 4
n_lights: 4
rig_spp: 8
refine: false
refine_iters: 2
fit_lights: 2
ps_modes: [bump, geometry]
families: [simulator, other]
n_targets: 4
target_mode: geometry
target_size: 256
budget: 100
popsize: 10
methods: [pso, regressor, generator_fit, regressor_generator_fit, nearest_neighbour]
losses: {texture: 1.0, shading_mse: 0.01}
lr: 0.04
prior_weight: 0.05
nn_entries: 1000
build:
  database: {n_maps: 2000, size: 128, seed: 7, levels: 2, workers: 2}
checks: 10
polish: 0.3
