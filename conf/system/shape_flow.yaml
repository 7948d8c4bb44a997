# Image-conditioned shape flow (trellis2/systems/slat_flow.py): official `slat_flow_img2shape_dit_1_3B_*`
# training settings. Frozen parts: the image conditioner (DINOv3 ViT-L/16, 1029 tokens at 512 px) and the
# shape SC-VAE decoder (validation meshes; sizes from conf/model/scvae_shape.yaml, weights: the SC-VAE
# stage-2 checkpoint or an exported decoder).
defaults:
  - /model/scvae_shape@scvae
  - _self_
name: shape_flow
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
scvae:
  decoder:
    resolution: 512            # the O-Voxel resolution the decoder outputs (the latents' source resolution)
scvae_weights: null            # e.g. outputs/scvae_stage2/checkpoints/last.ckpt or exports/decoder.safetensors
latent_stats: ${data.path}/latent_${data.latent}_stats.json   # dataset stats; `official` for released weights
timestep_sampler: uniform      # official shape/material flows: t ~ U(0, 1)
p_uncond: 0.1                  # CFG dropout: the condition becomes zeros for 10% of the samples
null_condition: zeros
cond_shape: null
sigma_min: 1.0e-5
loss_bins: 10
sampler:                       # validation generation: the official shape sampler (pipeline.json)
  name: euler
  steps: 12
  guidance_strength: 7.5
  guidance_rescale: 0.5
  guidance_interval: [0.6, 1.0]
  rescale_t: 3.0
val_samples: 4                 # generated per validation run (first batch) for val/md, val/f1
log_images: 4                  # validation image rows: reference (SC-VAE decode of the true latent) | generated
image_size: 256
val_points: 100000             # surface samples per mesh for MD / F1
val_max_voxels: 4000000
elastic:                       # official LinearMemoryController: peak memory ≤ 0.75 of the device
  budget_bytes: null           # null: the CUDA device's total memory
  target_ratio: 0.75
  max_ratio_start: 0.5
