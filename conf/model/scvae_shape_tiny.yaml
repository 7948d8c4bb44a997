# Shape SC-VAE at CPU size (preset `tiny`): same topology as the paper (5 stages, ×16 down, ×2
# channels per stage, one ConvNeXt block per stage), 1.39 M encoder + 3.27 M decoder parameters.
defaults:
  - /model_preset/scvae_encoder@encoder: tiny
  - /model_preset/scvae_shape_decoder@decoder: tiny
  - _self_
encoder:
  name: scvae_encoder
  use_checkpoint: false
decoder:
  name: scvae_shape_decoder
  use_checkpoint: false
