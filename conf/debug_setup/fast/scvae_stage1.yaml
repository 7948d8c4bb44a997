# @package _global_
# `+experiment=scvae_stage1 debug=fast`: the shared SC-VAE CPU setup with the `tiny` widths
# (read from conf/model_preset/*/tiny.yaml, the one place they are written).
defaults:
  - /debug_setup/scvae_fast@_here_
  - _self_
model:
  encoder:
    model_channels: ${trellis2.model_preset:scvae_encoder,tiny,model_channels}
    num_blocks: ${trellis2.model_preset:scvae_encoder,tiny,num_blocks}
    latent_channels: ${trellis2.model_preset:scvae_encoder,tiny,latent_channels}
  decoder:
    model_channels: ${trellis2.model_preset:scvae_shape_decoder,tiny,model_channels}
    num_blocks: ${trellis2.model_preset:scvae_shape_decoder,tiny,num_blocks}
    latent_channels: ${trellis2.model_preset:scvae_shape_decoder,tiny,latent_channels}

