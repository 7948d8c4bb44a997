# Sparse-structure VAE encoder, paper topology (3 levels, ×4 down, 8 latent channels) at 1/4 width.
in_channels: 1
latent_channels: 8
channels: [8, 32, 128]
num_res_blocks: 2
num_res_blocks_middle: 2
use_checkpoint: false
