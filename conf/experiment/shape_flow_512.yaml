# @package _global_
# Image-conditioned shape flow at 512³ (paper Sec. 3.3 / official `slat_flow_img2shape_dit_1_3B_512_bf16`): the 1.3 B
# sparse DiT on the 32-channel shape SC-VAE latents (32³ latent grid), conditioned on DINOv3 tokens of
# one random rendered view; uniform t, CFG dropout 0.1, AdamW betas (0.9, 0.95) wd 0.01, EMA 0.9999,
# adaptive clipping, bf16 autocast, elastic gradient checkpointing, lr 1e-4, 8 samples per GPU in 2 micro-batches.
#   python -m trellis2.train +experiment=shape_flow_512 data.path=data/latents_512 trainer.devices=8 \
#     system.scvae_weights=outputs/scvae_stage2/runs/<run>/checkpoints/last.ckpt \
#     system.conditioner.model=path/to/dinov3-vitl16-pretrain-lvd1689m
# Data: tools/encode_latents.py --resolution 512 --name shape_512. Released weights: init_from=ckpts/slat_flow_img2shape_dit_1_3B_512_bf16.safetensors with
# system.latent_stats=official (the released normalisation).
# `debug=fast` (tests) swaps in the tiny presets, a tiny randomly initialised DINOv3 and 4 synthetic 64³
# assets encoded by random tiny SC-VAE encoders, made on first use.
defaults:
  - override /data: shape_flow
  - override /model: shape_flow
  - override /system: shape_flow
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: shape_flow_512
data:
  path: ${oc.select:paths.data_dir,data}/latents_512
  latent: shape_512
  max_batch_size: 4             # official 8 per GPU in 2 micro-batches
system:
  scvae:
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
