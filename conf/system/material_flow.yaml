# Image- and shape-conditioned material flow (trellis2/systems/slat_flow.py): official
# `slat_flow_imgshape2tex_dit_1_3B_*` settings. The normalised shape latent (shape_stats: the shape flow's
# statistics) is concatenated to the noisy material latent. Frozen: the conditioner, the material SC-VAE
# decoder and the shape SC-VAE decoder (fine voxels, subdivision guide and mesh of the validation decode).
defaults:
  - /model/scvae_material@scvae
  - /model/scvae_shape@shape_scvae
  - _self_
name: material_flow
optimizer:                     # official: AdamW lr 1e-4, betas (0.9, 0.95), wd 0.01 on all parameters
  name: AdamW
  lr: 1.0e-4
  betas: [0.9, 0.95]
  weight_decay: 0.01
  eps: 1.0e-8
scheduler: null                # official: no schedule, no warm-up
grad_checkpointing: null
seed: ${seed}
conditioner:
  name: dinov3
  model: facebook/dinov3-vitl16-pretrain-lvd1689m   # or a local model directory (gated on the Hub)
  image_size: ${data.image_size}
  dtype: float32               # runs under the trainer's autocast (official: bf16 in training)
scvae_weights: null            # material SC-VAE: e.g. outputs/scvae_material_stage2/checkpoints/last.ckpt
shape_scvae:
  decoder:
    resolution: 512            # the O-Voxel resolution of the decoded shape (the latents' source resolution)
shape_scvae_weights: null      # shape SC-VAE: e.g. outputs/scvae_stage2/checkpoints/last.ckpt
latent_stats: ${data.path}/latent_${data.latent}_stats.json   # dataset stats; `official` for released weights
shape_stats: ${data.path}/latent_${data.concat_latent}_stats.json   # of the concat_cond (official: the shape stats)
timestep_sampler: uniform      # official shape/material flows: t ~ U(0, 1)
p_uncond: 0.1                  # CFG dropout: the condition becomes zeros for 10% of the samples
null_condition: zeros
cond_shape: null
sigma_min: 1.0e-5
loss_bins: 10
sampler:                       # the official texture sampler (pipeline.json): no guidance
  name: euler
  steps: 12
  guidance_strength: 1.0
  guidance_rescale: 0.0
  guidance_interval: [0.6, 0.9]
  rescale_t: 3.0
val_samples: 4                 # generated per validation run (first batch) for val/psnr_base_color, val/psnr
log_images: 4                  # validation image rows: base colour on the decoded mesh, reference | generated
image_size: 256
val_max_voxels: 4000000
elastic:                       # official LinearMemoryController: peak memory ≤ 0.75 of the device
  budget_bytes: null           # null: the CUDA device's total memory
  target_ratio: 0.75
  max_ratio_start: 0.5
