# @package _global_
# `+experiment=shape_flow_1024 debug=fast`: the tiny presets (values read from conf/model_preset/*/tiny.yaml,
# the one place they are written) on synthetic CPU-size latents.
data:
  path: ${paths.data_dir}/synthetic_fast_slat64
  latent: shape_64
  image_size: 32
  synthetic:
    num: 4
    seed: 0
    resolution: 64
    kinds:
    - shape
    - material
    num_views: 2
    view_size: 64
    val_fraction: 0.5
    workers: 1
  max_tokens_per_sample: null
  max_voxels: 4096
  num_workers: 0
  shuffle_buffer: 2
model:
  in_channels: 8
  out_channels: 8
  cond_channels: 32
  model_channels: ${trellis2.model_preset:shape_flow,tiny,model_channels}
  num_blocks: ${trellis2.model_preset:shape_flow,tiny,num_blocks}
  num_heads: ${trellis2.model_preset:shape_flow,tiny,num_heads}
system:
  conditioner:
    model: null
    image_size: 32
    random_init:
      hidden_size: 32
      intermediate_size: 64
      num_hidden_layers: 2
      num_attention_heads: 2
      num_register_tokens: 4
      patch_size: 16
      image_size: 32
  scvae:
    decoder:
      resolution: 64
      model_channels: ${trellis2.model_preset:scvae_shape_decoder,tiny,model_channels}
      num_blocks: ${trellis2.model_preset:scvae_shape_decoder,tiny,num_blocks}
      latent_channels: ${trellis2.model_preset:scvae_shape_decoder,tiny,latent_channels}
      use_checkpoint: false
    encoder:
      model_channels: ${trellis2.model_preset:scvae_encoder,tiny,model_channels}
      num_blocks: ${trellis2.model_preset:scvae_encoder,tiny,num_blocks}
      latent_channels: ${trellis2.model_preset:scvae_encoder,tiny,latent_channels}
      use_checkpoint: false
  elastic: null
  sampler:
    steps: 2
  val_samples: 1
  log_images: 1
  image_size: 32
  val_points: 2000
  val_max_voxels: 30000
