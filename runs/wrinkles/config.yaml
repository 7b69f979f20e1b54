# Default config of the wrinkles experiment (merged over runs/wrinkles/experiment.py:WrinklesConfig).
# Sized for <= 15 minutes on 2 CPU cores; `quick=true` shrinks everything for tests.
size: 128
mode: bump
spp: 4
n_lights: 4
rig_spp: 8
refine: true
refine_iters: 2
fit_lights: 2
n_targets: 5
budget: 100
popsize: 10
database_size: 300
methods: [pso, cmaes, database_pso]
mse_weight: 0.01
