# Dense SS flow at the official size (ss_flow_img_dit_1_3B_64_bf16): 1,292,179,976 parameters.
resolution: 16
in_channels: 8
out_channels: 8
model_channels: 1536
cond_channels: 1024
num_blocks: 30
num_heads: 12
mlp_ratio: 5.3334
