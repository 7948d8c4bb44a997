# Sparse-structure VAE decoder at CPU size: paper topology (3 levels, ×4 up, 8 latent channels),
# one ResBlock per level.
out_channels: 1
latent_channels: 8
channels: [32, 16, 8]
num_res_blocks: 1
num_res_blocks_middle: 1
use_checkpoint: false
