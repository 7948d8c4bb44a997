# @package _global_
# Image- and shape-conditioned material flow at 1024³ (official `slat_flow_imgshape2tex_dit_1_3B_1024_bf16`): the
# 1.3 B sparse DiT on the material SC-VAE latents with the normalised shape latents concatenated
# (64³ latent grid), conditioned on DINOv3 tokens of
# one random rendered view; uniform t, CFG dropout 0.1, AdamW betas (0.9, 0.95) wd 0.01, EMA 0.9999,
# adaptive clipping, bf16 autocast, elastic gradient checkpointing, lr 2e-5, 2 samples per GPU, max 32768 tokens.
#   python -m trellis2.train +experiment=material_flow_1024 data.path=data/latents_1024 trainer.devices=8 \
#     system.scvae_weights=outputs/scvae_material_stage2/runs/<run>/checkpoints/last.ckpt \
#     system.shape_scvae_weights=outputs/scvae_stage2/runs/<run>/checkpoints/last.ckpt \
#     init_from=outputs/material_flow_512/runs/<run>/checkpoints/last.ckpt \
#     system.conditioner.model=path/to/dinov3-vitl16-pretrain-lvd1689m
# init_from: the material_flow_512 run (official: finetune_ckpt.denoiser = the 512 checkpoint, loaded
# shape-tolerantly); without it the fine-tune starts from scratch.
# Data: tools/encode_latents.py --resolution 1024 --name material_1024 --kind material (and shape_1024, joined with trellis2.data.latents.join_latents). Released weights: init_from=ckpts/slat_flow_imgshape2tex_dit_1_3B_1024_bf16.safetensors with
# system.latent_stats=official system.shape_stats=official (the released normalisation).
# `debug=fast` (tests) swaps in the tiny presets, a tiny randomly initialised DINOv3 and 4 synthetic 64³
# assets encoded by random tiny SC-VAE encoders, made on first use.
defaults:
  - override /data: material_flow
  - override /model: material_flow
  - override /system: material_flow
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: material_flow_1024
data:
  path: ${oc.select:paths.data_dir,data}/latents_1024
  latent: material_1024
  concat_latent: shape_1024
  image_size: 1024              # DINOv3 at 1024 px: 4101 tokens (official ft1024)
  max_tokens_per_sample: 32768  # official max_tokens at 1024 (64³ latent grid)
  max_voxels: 65536             # 2 samples per GPU of up to 32768 tokens
  max_batch_size: 2
system:
  optimizer:
    lr: 2.0e-5                  # official ft1024
  elastic:
    max_ratio_start: 0.25       # official ft1024
  shape_scvae:
    decoder:
      resolution: 1024
trainer:
  max_steps: 1000000
  val_check_interval: 10000
  limit_val_batches: 4
  log_every_n_steps: 100
callbacks:
  model_checkpoint:
    every_n_train_steps: 1000
