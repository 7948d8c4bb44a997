# @package _global_
# Shape SC-VAE, stage 1 (paper Sec. SC-VAE training; official `shape_vae_next_dc_f16c32`): 256³
# O-Voxels → 16³ latents, direct losses (vertex MSE, flag BCE, subdivision BCE, KL), AdamW lr 1e-4,
# EMA 0.9999, adaptive gradient clipping (min(1, p95 of the last 1000 norms)), 1e6 steps.
#   python -m trellis2.train +experiment=scvae_stage1 data.path=data/shards trainer.devices=8
# `debug=fast` (tests) swaps in the tiny preset on a few synthetic 64³ assets made on first use.
defaults:
  - override /data: ovoxel
  - override /model: scvae_shape
  - override /system: shape_vae
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: scvae_stage1
data:
  resolution: 256
  with_mesh: false             # stage 1 needs no render targets
  max_sample_voxels: 1000000   # official max_active_voxels
  max_voxels: 1000000          # voxel budget of one micro-batch
  max_batch_size: 4            # official: 8 samples per GPU in 2 splits
model:
  decoder:
    resolution: ${data.resolution}   # the decoder's voxel grid
trainer:
  max_steps: 1000000
  accumulate_grad_batches: 2
  val_check_interval: 10000
  limit_val_batches: 8
  log_every_n_steps: 100
callbacks:
  model_checkpoint:
    every_n_train_steps: 10000
  reconstruction:
    name: scvae_reconstruction
    num_samples: 4
    image_size: 512
