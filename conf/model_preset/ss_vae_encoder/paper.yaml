# Sparse-structure VAE encoder, the paper's configuration (official `ss_enc_conv3d_16l8_fp16`):
# 64³ occupancy → 8×16³ latent, 59,298,192 parameters.
in_channels: 1
latent_channels: 8
channels: [32, 128, 512]      # per level, fine → coarse (×2 down between levels)
num_res_blocks: 2
num_res_blocks_middle: 2
use_checkpoint: false
