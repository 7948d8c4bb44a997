# Sparse shape flow, small (about 27 M parameters): width 384, 8 blocks, head width 64.
in_channels: 32
out_channels: 32
model_channels: 384
cond_channels: 1024
num_blocks: 8
num_heads: 6
mlp_ratio: 5.3334
