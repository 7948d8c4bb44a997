# SC-VAE material decoder, preset `paper`: stages coarse → fine (the official convention).
out_channels: 6                # base colour (3), metallic, roughness, alpha in [−1, 1]
model_channels: [1024, 512, 256, 128, 64]
num_blocks: [4, 16, 8, 4, 0]
latent_channels: 32
mlp_ratio: 4.0
