# Dense SS flow DiT, the paper's configuration (official `ss_flow_img_dit_1_3B_64_bf16`, 1.29 B
# parameters): 8×16³ latent, 30 blocks of width 1536, 12 heads, DINOv3 context of width 1024. The sizes
# are the preset conf/model_preset/ss_flow/paper.yaml (the one source of the numbers).
defaults:
  - /model_preset/ss_flow@_here_: paper
  - _self_
name: ss_flow
