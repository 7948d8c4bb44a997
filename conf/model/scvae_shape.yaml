# Shape SC-VAE, the paper's configuration (official `shape_vae_next_dc_f16c32`, paper Table 6):
# encoder 354,385,392 and decoder 474,231,463 parameters; latent 32 channels on unique(coords // 16).
# The widths are the presets conf/model_preset/scvae_*/paper.yaml; the decoder's voxel resolution
# comes from the experiment (`model.decoder.resolution: ${data.resolution}`).
defaults:
  - /model_preset/scvae_encoder@encoder: paper
  - /model_preset/scvae_shape_decoder@decoder: paper
  - _self_
encoder:
  name: scvae_encoder
  use_checkpoint: [true, true, false, false, false]   # official stage 1: the two finest stages
decoder:
  name: scvae_shape_decoder
  use_checkpoint: [false, false, false, true, true]
