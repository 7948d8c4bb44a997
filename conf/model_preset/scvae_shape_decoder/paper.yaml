# SC-VAE shape decoder, preset `paper`: stages coarse → fine (the official convention).
voxel_margin: 0.5              # vertices in (−0.5, 1.5) voxel units
model_channels: [1024, 512, 256, 128, 64]
num_blocks: [4, 16, 8, 4, 0]
latent_channels: 32
mlp_ratio: 4.0
