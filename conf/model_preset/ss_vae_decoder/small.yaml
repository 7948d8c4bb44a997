# Sparse-structure VAE decoder, paper topology (3 levels, ×4 up, 8 latent channels) at 1/4 width.
out_channels: 1
latent_channels: 8
channels: [128, 32, 8]
num_res_blocks: 2
num_res_blocks_middle: 2
use_checkpoint: false
