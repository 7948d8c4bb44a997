# Shape SC-VAE, stage 2: stage-1 losses plus render losses on the decoded mesh (train-mode extraction
# with ground-truth flags), one training camera per sample whose near plane slices the object.
defaults:
  - shape_vae
  - _self_
optimizer:
  lr: 1.0e-5
expect_init_from: true         # warn when started without init_from (trains from scratch)
render:
  resolution: 1024             # official shape render resolution
  mask: 1.0                    # L1 of the silhouettes
  depth: 10.0                  # L1 of camera z (raw, as the official; depth_normalize divides by 2)
  normal: 1.0                  # weight of [L1 + ssim·(1 − SSIM) + lpips·LPIPS] on the normal maps
  ssim: 0.2
  lpips: 0.2
  depth_normalize: false       # official: raw camera z; true divides by the far−near span (2)
  normal_facing: away          # official: face normals flipped away from the viewer
  r_min: 2.0                   # camera radius range: 1/r² ~ U(1/r_max², 1/r_min²)
  r_max: 100.0
  lpips_pretrained: true       # VGG16 trunk from disk (trellis2.render.load_lpips); false: random trunk (smoke runs); auto: random when missing
  lpips_path: null
  rasterizer: torch
