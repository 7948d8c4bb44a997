# Sparse material flow at CPU size (about 0.4 M parameters): width 64, 2 blocks, 2 heads of 32. in_channels = 32 noisy texture + 32 normalised shape (concat_cond).
in_channels: 64
out_channels: 32
model_channels: 64
cond_channels: 1024
num_blocks: 2
num_heads: 2
mlp_ratio: 5.3334
