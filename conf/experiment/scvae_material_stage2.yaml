# @package _global_
# Material SC-VAE, stage 2 (official `tex_vae_next_dc_f16c32_ft_512`): 512³, L1 + KL plus render
# losses on the base-colour and metallic-roughness-alpha maps (0.2 SSIM + 0.2 LPIPS each, 512²), lr 1e-5.
#   python -m trellis2.train +experiment=scvae_material_stage2 data.path=data/shards \
#       init_from=outputs/scvae_material_stage1/runs/<run>/checkpoints/last.ckpt
defaults:
  - override /data: ovoxel_material
  - override /model: scvae_material
  - override /system: material_vae_stage2
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: scvae_material_stage2
data:
  resolution: 512
  with_mesh: true              # textured ground-truth meshes for the render losses
  max_sample_voxels: 1000000
  max_voxels: 1000000
  max_batch_size: 2            # official: 4 samples per GPU in 2 splits
model:
  encoder: {use_checkpoint: true}
  decoder: {use_checkpoint: true}
trainer:
  max_steps: 1000000
  accumulate_grad_batches: 2
  val_check_interval: 5000
  limit_val_batches: 8
  log_every_n_steps: 100
callbacks:
  model_checkpoint:
    every_n_train_steps: 5000
  reconstruction:
    name: scvae_reconstruction
    num_samples: 4
    image_size: 512
