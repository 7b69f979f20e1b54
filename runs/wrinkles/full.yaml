# Full configuration: `drlab run wrinkles --config runs/wrinkles/full.yaml` (merged over
# config.yaml). A 5,000-map database, longer regressor and generator training (one-off, cached),
# more targets, and PSO at 400 evaluations as the issue's goal reference.
n_targets: 6
reference_budgets: [400]
build:
  database: {n_maps: 5000, size: 128, seed: 7, levels: 2, workers: 2}
  regressor: {width: 8, steps: 4000}
  generator: {param_samples: 800, steps: 4000, test_params: 48}
refine: true
