# @package _global_
# The training spine's test fixture (not a 3D model): an MLP fitting a fixed synthetic function.
# Trains in seconds on a CPU; the spine's resume, multi-node, export and fine-tune tests use it.
#   python -m trellis2.train +experiment=toy
defaults:
  - override /data: synthetic_vectors
  - override /model: toy_mlp
  - override /system: toy_regression
  - override /trainer: cpu

task_name: toy
model:
  in_dim: ${data.in_dim}
  out_dim: ${data.out_dim}
trainer:
  max_steps: 300
  val_check_interval: 100
  log_every_n_steps: 10
callbacks:
  model_checkpoint:
    every_n_train_steps: 100
  ema:
    decay: 0.99
  grad_clip:
    buffer_size: 50
