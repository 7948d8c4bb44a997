# SC-VAE shape decoder, preset `tiny`: stages coarse → fine (the official convention).
voxel_margin: 0.5              # vertices in (−0.5, 1.5) voxel units
model_channels: [128, 64, 32, 16, 8]
num_blocks: [1, 1, 1, 1, 0]
latent_channels: 8
mlp_ratio: 4.0
