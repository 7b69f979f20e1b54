# Full configuration: `drlab run wrinkles --config runs/wrinkles/full.yaml` (merged over
# config.yaml). The same cached build as the default (5,000 maps), more targets, light
# refinement, and PSO at 400 evaluations as the issue's goal reference.
n_targets: 6
reference_budgets: [400]
refine: true
