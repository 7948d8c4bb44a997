# @package _global_
# Sparse-structure VAE (the SS stage's dense conv VAE; TRELLIS v1 `ss_vae_conv3d_16l8_fp16`): 64³
# occupancy ⇄ 8×16³ latents, soft-Dice + 1e-3·KL, AdamW lr 1e-4 (no weight decay), EMA 0.9999, adaptive
# gradient clipping, fp16 mixed precision with a dynamic loss scale from 2^20, 4 grids per GPU, 1e6 steps.
#   python -m trellis2.train +experiment=ss_vae data.path=data/shards trainer.devices=8
# The occupancy is unique(coords // (R/64)) of the shards' O-Voxels at data.resolution (official: the
# 1024 shape-latent coords; any multiple of 64 that the shards hold works, e.g. data.resolution=256).
# Fine-tune the released weights with
#   init_from='{encoder: ckpts/ss_enc_conv3d_16l8_fp16.safetensors, decoder: ckpts/ss_dec_conv3d_16l8_fp16.safetensors}'
# `debug=fast` (tests) swaps in the tiny presets on 32³ grids of the synthetic assets the SC-VAE
# experiments' `debug=fast` uses (made on first use), in fp32: reduced-precision 3D convolutions are
# orders of magnitude slower than fp32 ones on CPUs.
defaults:
  # the tiny model of `debug=fast`, straight from the presets
  - /model_preset/ss_vae_encoder@debug_overrides.fast.model.encoder: tiny
  - /model_preset/ss_vae_decoder@debug_overrides.fast.model.decoder: tiny
  - override /data: ss_vae
  - override /model: ss_vae
  - override /system: ss_vae
  - override /trainer: gpu
  - override /trainer/precision: fp16_mixed

task_name: ss_vae
data:
  resolution: 1024
  grid: 64
  batch_size: 4                # official batch_size_per_gpu 4, batch_split 1
trainer:
  max_steps: 1000000
  val_check_interval: 10000
  limit_val_batches: 8
  log_every_n_steps: 100
callbacks:
  model_checkpoint:
    every_n_train_steps: 10000

debug_overrides:
  fast:
    data:
      path: ${paths.data_dir}/synthetic_fast_32
      resolution: 32
      grid: 32                 # the model is fully convolutional: 32³ → 8³ latents
      synthetic: {num: 4, seed: 0, resolutions: [32], num_views: 0, workers: 1, val_fraction: 0.5}
      batch_size: 2
      num_workers: 0
      shuffle_buffer: 2
    trainer:
      precision: 32-true
      plugins: null
    system:
      log_images: 1
