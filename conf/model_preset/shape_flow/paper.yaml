# Sparse shape flow at the official size: 1,292,253,728 parameters.
in_channels: 32
out_channels: 32
model_channels: 1536
cond_channels: 1024
num_blocks: 30
num_heads: 12
mlp_ratio: 5.3334
