# Sparse material flow DiT, the paper's configuration (official
# `slat_flow_imgshape2tex_dit_1_3B_{512,1024}_bf16`): input 64 = noisy material latent 32 ‖ normalised shape
# latent 32, output 32. Sizes from conf/model_preset/material_flow/paper.yaml.
defaults:
  - /model_preset/material_flow@_here_: paper
  - _self_
name: material_flow
