# @package _global_
# `+experiment=ss_flow debug=fast`: the tiny presets (values read from conf/model_preset/*/tiny.yaml, the one
# place they are written) on CPU-size data.
data:
  path: ${paths.data_dir}/synthetic_fast_32_views
  resolution: 32
  grid: 32                     # fully convolutional SS VAE: 32³ → 8³ latents (8³ = 512 DiT tokens)
  image_size: 32
  synthetic: {num: 4, seed: 0, resolutions: [32], num_views: 2, view_size: 64, workers: 1, val_fraction: 0.5}
  batch_size: 2
  num_workers: 0
  shuffle_buffer: 2
trainer:                       # fp32: reduced-precision 3D convolutions are very slow on CPUs
  precision: 32-true
  plugins: null
model:
  model_channels: ${trellis2.model_preset:ss_flow,tiny,model_channels}
  num_blocks: ${trellis2.model_preset:ss_flow,tiny,num_blocks}
  num_heads: ${trellis2.model_preset:ss_flow,tiny,num_heads}
  resolution: 8
  cond_channels: 32            # the tiny conditioner's width
system:
  ss_vae:
    encoder:
      channels: ${trellis2.model_preset:ss_vae_encoder,tiny,channels}
      num_res_blocks: ${trellis2.model_preset:ss_vae_encoder,tiny,num_res_blocks}
      num_res_blocks_middle: ${trellis2.model_preset:ss_vae_encoder,tiny,num_res_blocks_middle}
      use_checkpoint: ${trellis2.model_preset:ss_vae_encoder,tiny,use_checkpoint}
    decoder:
      channels: ${trellis2.model_preset:ss_vae_decoder,tiny,channels}
      num_res_blocks: ${trellis2.model_preset:ss_vae_decoder,tiny,num_res_blocks}
      num_res_blocks_middle: ${trellis2.model_preset:ss_vae_decoder,tiny,num_res_blocks_middle}
      use_checkpoint: ${trellis2.model_preset:ss_vae_decoder,tiny,use_checkpoint}
  conditioner:
    model: null
    image_size: 32
    random_init: {hidden_size: 32, intermediate_size: 64, num_hidden_layers: 2, num_attention_heads: 2,
                  num_register_tokens: 4, patch_size: 16, image_size: 32}
  sampler:
    steps: 2
  val_samples: 1
  log_images: 1
