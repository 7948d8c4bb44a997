# SC-VAE encoder, preset `small`: stages fine → coarse (the official convention).
in_channels: 6                 # dual vertex − 0.5 (3), flags − 0.5 (3); PBR: 6 material channels
model_channels: [16, 32, 64, 128, 256]
num_blocks: [0, 1, 1, 1, 1]
latent_channels: 8
mlp_ratio: 4.0
