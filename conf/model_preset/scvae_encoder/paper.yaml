# SC-VAE encoder, preset `paper`: stages fine → coarse (the official convention).
in_channels: 6                 # dual vertex − 0.5 (3), flags − 0.5 (3); PBR: 6 material channels
model_channels: [64, 128, 256, 512, 1024]
num_blocks: [0, 4, 8, 16, 4]
latent_channels: 32
mlp_ratio: 4.0
