# SC-VAE material decoder, preset `tiny`: stages coarse → fine (the official convention).
out_channels: 6                # base colour (3), metallic, roughness, alpha in [−1, 1]
model_channels: [128, 64, 32, 32, 16]   # the two finest stages wider than the shape decoder's: textures
num_blocks: [1, 1, 1, 1, 0]
latent_channels: 8
mlp_ratio: 4.0
