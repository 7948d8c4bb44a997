# Sparse-structure VAE, the paper's configuration (TRELLIS v1 `ss_{enc,dec}_conv3d_16l8_fp16`, reused by
# TRELLIS.2): 64³ occupancy ⇄ 8×16³ latent, 59,298,192 + 73,671,201 parameters. The sizes are the
# presets conf/model_preset/ss_vae_{encoder,decoder}/paper.yaml (the one source of the numbers).
defaults:
  - /model_preset/ss_vae_encoder@encoder: paper
  - /model_preset/ss_vae_decoder@decoder: paper
  - _self_
encoder:
  name: ss_vae_encoder
decoder:
  name: ss_vae_decoder
