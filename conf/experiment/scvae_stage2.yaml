# @package _global_
# Shape SC-VAE, stage 2 (official `shape_vae_next_dc_f16c32_ft_512`): fine-tunes stage 1 at 512³
# (32³ latents) with render losses added — mask L1, depth L1 ×10, normal L1 + 0.2 SSIM + 0.2 LPIPS at
# 1024² from one slicing training camera per sample — AdamW lr 1e-5, all stages checkpointed.
#   python -m trellis2.train +experiment=scvae_stage2 data.path=data/shards \
#       init_from=outputs/scvae_stage1/runs/<run>/checkpoints/last.ckpt
# Official weights: init_from='{encoder: shape_enc_next_dc_f16c32_fp16.safetensors,
#   decoder: shape_dec_next_dc_f16c32_fp16.safetensors}' (or a list of the two files).
# Without init_from it trains from scratch and warns.
defaults:
  - override /data: ovoxel
  - override /model: scvae_shape
  - override /system: shape_vae_stage2
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: scvae_stage2
data:
  resolution: 512
  with_mesh: true              # ground-truth meshes for the render losses
  max_sample_voxels: 1000000
  max_voxels: 1000000
  max_batch_size: 2            # official: 4 samples per GPU in 2 splits
model:
  encoder: {use_checkpoint: true}
  decoder:
    use_checkpoint: true
    resolution: ${data.resolution}   # the decoder's voxel grid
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
