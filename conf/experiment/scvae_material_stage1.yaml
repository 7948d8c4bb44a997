# @package _global_
# Material SC-VAE, stage 1 (official `tex_vae_next_dc_f16c32`): PBR voxels (base colour, metallic,
# roughness, alpha in [−1, 1]) at 256³, L1 + 1e-6 KL, AdamW lr 1e-4, EMA 0.9999, adaptive clipping.
#   python -m trellis2.train +experiment=scvae_material_stage1 data.path=data/shards
defaults:
  - override /data: ovoxel_material
  - override /model: scvae_material
  - override /system: material_vae
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: scvae_material_stage1
data:
  resolution: 256
  with_mesh: false             # as the official tex stage 1
  max_sample_voxels: 1000000
  max_voxels: 1000000
  max_batch_size: 8            # official: 8 samples per GPU, 1 split
trainer:
  max_steps: 1000000
  val_check_interval: 10000
  limit_val_batches: 8
  log_every_n_steps: 100
callbacks:
  model_checkpoint:
    every_n_train_steps: 10000
