# Material SC-VAE at CPU size (preset `tiny`).
defaults:
  - /model_preset/scvae_encoder@encoder: tiny
  - /model_preset/scvae_material_decoder@decoder: tiny
  - _self_
encoder:
  name: scvae_encoder
  use_checkpoint: false
decoder:
  name: scvae_material_decoder
  use_checkpoint: false
