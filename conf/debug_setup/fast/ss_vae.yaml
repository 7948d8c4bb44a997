# @package _global_
# `+experiment=ss_vae debug=fast`: the tiny presets (values read from conf/model_preset/*/tiny.yaml, the one
# place they are written) on CPU-size data.
model:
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
