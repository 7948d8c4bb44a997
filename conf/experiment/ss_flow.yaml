# @package _global_
# Image-conditioned sparse-structure flow (paper Sec. 3.3 / official `ss_flow_img_dit_1_3B_64_bf16`):
# the 1.3 B dense DiT on 8×16³ SS latents of 64³ occupancies, conditioned on DINOv3 tokens of one random
# rendered view; logitNormal(1, 1) t, CFG dropout 0.1, AdamW lr 1e-4 betas (0.9, 0.95) wd 0.01, EMA 0.9999,
# adaptive gradient clipping, bf16 autocast, 8 samples per GPU in 4 micro-batches, 1e6 steps.
#   python -m trellis2.train +experiment=ss_flow data.path=data/shards trainer.devices=8 \
#     system.ss_vae.encoder_weights=ckpts/ss_enc_conv3d_16l8_fp16.safetensors \
#     system.ss_vae.decoder_weights=ckpts/ss_dec_conv3d_16l8_fp16.safetensors \
#     system.conditioner.model=path/to/dinov3-vitl16-pretrain-lvd1689m
# Pre-encoded SS latents instead of on-the-fly encoding (tools/encode_latents.py --ss-encoder ... --ss-name ss):
#   data=latent data.ss=ss data.image_size=512 (one random view per sample, the same official crop)
# Fine-tune the released flow: init_from=ckpts/ss_flow_img_dit_1_3B_64_bf16.safetensors (official key
# names; loaded shape-tolerantly into the `model` export).
# `debug=fast` (tests) swaps in the tiny presets, a tiny randomly initialised DINOv3 and a few synthetic
# 64³ assets with rendered views made on first use.
defaults:
  # the tiny models of `debug=fast`, straight from the presets
  - /model_preset/ss_flow@debug_overrides.fast.model: tiny
  - /model_preset/ss_vae_encoder@debug_overrides.fast.system.ss_vae.encoder: tiny
  - /model_preset/ss_vae_decoder@debug_overrides.fast.system.ss_vae.decoder: tiny
  - override /data: ss_flow
  - override /model: ss_flow
  - override /system: ss_flow
  - override /trainer: gpu
  - override /trainer/precision: bf16_mixed

task_name: ss_flow
data:
  resolution: 1024
  grid: 64
  image_size: 512
  batch_size: 2
trainer:
  max_steps: 1000000
  accumulate_grad_batches: 4     # 4 micro-batches of 2 = the official 8 per GPU
  val_check_interval: 10000
  limit_val_batches: 4
  log_every_n_steps: 100
callbacks:
  model_checkpoint:
    every_n_train_steps: 10000

debug_overrides:
  fast:
    data:
      path: ${paths.data_dir}/synthetic_fast_ss64_views
      resolution: 64
      image_size: 32
      synthetic: {num: 4, seed: 0, resolutions: [64], num_views: 2, view_size: 64, workers: 1, val_fraction: 0.5}
      batch_size: 2
      num_workers: 0
      shuffle_buffer: 2
    model:
      cond_channels: 32            # the tiny conditioner's width
    system:
      conditioner:
        model: null
        image_size: 32
        random_init: {hidden_size: 32, intermediate_size: 64, num_hidden_layers: 2, num_attention_heads: 2,
                      num_register_tokens: 4, patch_size: 16, image_size: 32}
      sampler:
        steps: 2
      val_samples: 1
      log_images: 1
