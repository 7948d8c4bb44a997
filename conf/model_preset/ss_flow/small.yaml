# Dense SS flow, small (about 27 M parameters): same topology, width 384, 8 blocks, head width 64.
resolution: 16
in_channels: 8
out_channels: 8
model_channels: 384
cond_channels: 1024
num_blocks: 8
num_heads: 6
mlp_ratio: 5.3334
