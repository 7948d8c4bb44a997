# SC-VAE material decoder, preset `small`: stages coarse → fine (the official convention).
out_channels: 6                # base colour (3), metallic, roughness, alpha in [−1, 1]
model_channels: [256, 128, 64, 32, 16]
num_blocks: [1, 1, 1, 1, 0]
latent_channels: 8
mlp_ratio: 4.0
