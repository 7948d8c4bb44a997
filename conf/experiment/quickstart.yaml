# @package _global_
# Quickstart: the tiny shape SC-VAE (1.4 M + 3.3 M parameters, same topology as the paper's) on
# procedural PBR assets at 64³, on a CPU in a few minutes. The sample data is generated and prepared
# automatically on the first run (data/synthetic_shards). Writes checkpoints, metrics (csv, summary.json)
# and reconstructed GLBs + images of held-out assets under outputs/quickstart/runs/<run>/.
#   python -m trellis2.train +experiment=quickstart
# About 5 min on a shared 2-core CPU; prefix OMP_NUM_THREADS=1 there (about 1 min, see docs/benchmarks.md).
defaults:
  - override /data: synthetic
  - override /model: scvae_shape_tiny
  - override /system: shape_vae
  - override /trainer: cpu

task_name: quickstart
data:
  with_mesh: true              # ground-truth meshes: reconstruction distance in validation
  max_voxels: 20000            # voxel budget of one batch (1-3 assets)
system:
  optimizer:
    lr: 3.0e-3                 # a short run: the tiny model tolerates a 30× higher rate
model:
  decoder:
    resolution: ${data.resolution}   # the decoder's voxel grid
trainer:
  max_steps: 150
  val_check_interval: 75
  limit_val_batches: 1
  log_every_n_steps: 5
callbacks:
  model_checkpoint:
    every_n_train_steps: 75
  ema:
    decay: 0.99
  grad_clip:
    buffer_size: 50
  reconstruction:
    name: scvae_reconstruction
    num_samples: 2
    image_size: 256
