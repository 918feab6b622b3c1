# The trainer of the dataset configs: one GPU, mixed precision, a progress line every 50 steps.
# A dataset config sets its epochs and its run folder on top (`config: trainer/gpu.yaml`).
seed_everything: 0
trainer:
  devices: 1
  precision: 16-mixed
  log_every_n_steps: 50
