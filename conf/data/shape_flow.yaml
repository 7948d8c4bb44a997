# Shape-flow data (trellis2.data.latents.LatentDataModule): the shape SC-VAE latents of each asset
# (latent_<latent>.npz, 32 channels on unique(coords // 16), from tools/encode_latents.py, which also writes
# latent_<latent>_stats.json beside them) and one prompt view (uniformly random in training), official crop.
# Batches are bounded by a token budget (max_voxels); every rank runs the same number of steps.
defaults:
  - latent
  - _self_
path: ${oc.select:paths.data_dir,data}/latents_512
latent: shape_512
image_size: 512                  # DINOv3 at 512 px: 1029 tokens
max_tokens_per_sample: 8192      # official max_tokens at 512 (32³ latent grid)
max_voxels: 32768                # token budget of one micro-batch (official 8 per GPU in 2 splits of ≤ 8192)
num_workers: 4
