# @package _global_
# `+experiment=quickstart_stage2 debug=fast`: the shared SC-VAE CPU setup with the `tiny` widths, from a
# random initialisation (a smoke run needs no quickstart run to start from).
defaults:
  - /debug_setup/scvae_fast@_here_
  - _self_
init_from: null
model:
  encoder:
    model_channels: ${trellis2.model_preset:scvae_encoder,tiny,model_channels}
    num_blocks: ${trellis2.model_preset:scvae_encoder,tiny,num_blocks}
    latent_channels: ${trellis2.model_preset:scvae_encoder,tiny,latent_channels}
  decoder:
    model_channels: ${trellis2.model_preset:scvae_shape_decoder,tiny,model_channels}
    num_blocks: ${trellis2.model_preset:scvae_shape_decoder,tiny,num_blocks}
    latent_channels: ${trellis2.model_preset:scvae_shape_decoder,tiny,latent_channels}
system:
  render: {resolution: 32, lpips_pretrained: false}   # no VGG weights needed on a CPU smoke run
callbacks:
  normal_metrics: {num_samples: 1, metric_args: {normal_maps: {resolution: 32, lpips: "off"}}}
