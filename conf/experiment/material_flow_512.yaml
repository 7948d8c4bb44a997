# @package _global_
# Image- and shape-conditioned material flow at 512³ (official `slat_flow_imgshape2tex_dit_1_3B_512_bf16`): the
# 1.3 B sparse DiT on the material SC-VAE latents with the normalised shape latents concatenated
# (32³ latent grid), conditioned on DINOv3 tokens of
# one random rendered view; uniform t, CFG dropout 0.1, AdamW betas (0.9, 0.95) wd 0.01, EMA 0.9999,
# adaptive clipping, bf16 autocast, elastic gradient checkpointing, lr 1e-4, 8 samples per GPU in 2 micro-batches.
#   python -m trellis2.train +experiment=material_flow_512 data.path=data/latents_512 trainer.devices=8 \
#     system.scvae_weights=outputs/scvae_material_stage2/runs/<run>/checkpoints/last.ckpt \
#     system.shape_scvae_weights=outputs/scvae_stage2/runs/<run>/checkpoints/last.ckpt \
#     system.conditioner.model=path/to/dinov3-vitl16-pretrain-lvd1689m
# Data: tools/encode_latents.py --resolution 512 --name material_512 --kind material (and shape_512, joined with trellis2.data.latents.join_latents). Released weights: init_from=ckpts/slat_flow_imgshape2tex_dit_1_3B_512_bf16.safetensors with
# system.latent_stats=official system.shape_stats=official (the released normalisation).
# `debug=fast` (tests) swaps in the tiny presets, a tiny randomly initialised DINOv3 and 4 synthetic 64³
# assets encoded by random tiny SC-VAE encoders, made on first use.
defaults:
  - override /data: material_flow
  - override /model: material_flow
  - override /system: material_flow
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: material_flow_512
data:
  path: ${oc.select:paths.data_dir,data}/latents_512
  latent: material_512
  concat_latent: shape_512
  max_batch_size: 4             # official 8 per GPU in 2 micro-batches
system:
  shape_scvae:
    decoder:
      resolution: 512
trainer:
  max_steps: 1000000
  accumulate_grad_batches: 2     # 2 micro-batches = the official 8 per GPU
  val_check_interval: 10000
  limit_val_batches: 4
  log_every_n_steps: 100
callbacks:
  model_checkpoint:
    every_n_train_steps: 10000
