# Sparse shape flow DiT, the paper's configuration (official `slat_flow_img2shape_dit_1_3B_{512,1024}_bf16`,
# 1.29 B parameters): 32-channel latents, 30 blocks of width 1536, 12 heads, DINOv3 context of width 1024.
# The sizes are the preset conf/model_preset/shape_flow/paper.yaml (the one source of the numbers).
defaults:
  - /model_preset/shape_flow@_here_: paper
  - _self_
name: shape_flow
