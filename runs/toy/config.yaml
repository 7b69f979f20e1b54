# Default config of the toy experiment (merged over runs/toy/experiment.py:ToyConfig).
steps: 60
lr: 0.02
losses:
  toy_mse: 1.0
checkpoint_every: 10
