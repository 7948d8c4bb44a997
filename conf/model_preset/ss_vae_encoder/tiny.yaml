# Sparse-structure VAE encoder at CPU size: paper topology (3 levels, ×4 down, 8 latent channels),
# one ResBlock per level.
in_channels: 1
latent_channels: 8
channels: [8, 16, 32]
num_res_blocks: 1
num_res_blocks_middle: 1
use_checkpoint: false
