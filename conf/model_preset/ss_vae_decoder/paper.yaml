# Sparse-structure VAE decoder, the paper's configuration (official `ss_dec_conv3d_16l8_fp16`):
# 8×16³ latent → 64³ occupancy logits, 73,671,201 parameters.
out_channels: 1
latent_channels: 8
channels: [512, 128, 32]      # per level, coarse → fine (conv + pixel shuffle ×2 up between levels)
num_res_blocks: 2
num_res_blocks_middle: 2
use_checkpoint: false
