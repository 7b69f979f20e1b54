# The seed's full D_T schedule (supplementary A): 2,000 Adam steps, lr 3e-5 -> 1e-5, every step
# rendered. Use: drlab run lego --style NAME --config runs/lego/full.yaml --out DIR
steps: 2000
lr: 3.0e-5
lr_end: 1.0e-5
render_every: 1
checkpoint_every: 100
log_grads_every: 250
