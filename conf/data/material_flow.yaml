# Material-flow data: the material SC-VAE latents (latent_<latent>.npz) with the shape latents on the same
# voxels (latent_<concat_latent>.npz, the flow's concat_cond) and one prompt view. Make the folder with
# tools/encode_latents.py (--kind shape and --kind material) and trellis2.data.latents.join_latents.
defaults:
  - shape_flow
  - _self_
latent: material_512
concat_latent: shape_512
