# Material (PBR) SC-VAE, the paper's configuration (official `tex_vae_next_dc_f16c32`):
# encoder 354,385,392 and decoder 474,216,006 parameters. Channels: base colour (3), metallic,
# roughness, alpha, each in [−1, 1]. The decoder has no subdivision heads: it follows a guide.
defaults:
  - /model_preset/scvae_encoder@encoder: paper
  - /model_preset/scvae_material_decoder@decoder: paper
  - _self_
encoder:
  name: scvae_encoder
  use_checkpoint: [true, true, false, false, false]
decoder:
  name: scvae_material_decoder
  use_checkpoint: [false, false, false, true, true]
