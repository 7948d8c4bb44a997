# Image-conditioned sparse-structure flow (trellis2/systems/ss_flow.py): official
# `ss_flow_img_dit_1_3B_64_bf16` training settings. Frozen parts: the image conditioner (DINOv3 ViT-L/16,
# 1029 tokens at 512 px, weights from a local directory or the Hugging Face cache only) and the SS VAE
# (encoder for `occupancy` batches, decoder for the validation IoU; TRELLIS v1's
# `ss_{enc,dec}_conv3d_16l8_fp16`, sizes from conf/model_preset/ss_vae_*/paper.yaml).
defaults:
  - /model_preset/ss_vae_encoder@ss_vae.encoder: paper
  - /model_preset/ss_vae_decoder@ss_vae.decoder: paper
  - _self_
name: ss_flow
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
  image_size: 512
  dtype: float32               # runs under the trainer's autocast (official: bf16 in training)
ss_vae:
  encoder:
    name: ss_vae_encoder
  decoder:
    name: ss_vae_decoder
  encoder_weights: null        # e.g. ckpts/ss_enc_conv3d_16l8_fp16.safetensors (microsoft/TRELLIS-image-large)
  decoder_weights: null        # e.g. ckpts/ss_dec_conv3d_16l8_fp16.safetensors
latent_stats: null             # official: SS latents are not normalised; {mean: [8], std: [8]} to normalise
timestep_sampler:
  name: logit_normal           # official SS flow: sigmoid(N(1, 1))
  mean: 1.0
  std: 1.0
p_uncond: 0.1                  # CFG dropout: the condition becomes zeros for 10% of the samples
null_condition: zeros          # official: zeros_like(cond), not a learned token
cond_shape: null
sigma_min: 1.0e-5
loss_bins: 10                  # train/loss_bin_k, val/loss_bin_k over k/10 <= t < (k+1)/10
sampler:                       # validation generation: the official SS sampler (pipeline.json)
  name: euler
  steps: 12
  guidance_strength: 7.5
  guidance_rescale: 0.7
  guidance_interval: [0.6, 1.0]
  rescale_t: 5.0
val_samples: 4                 # generated per validation run (first batch) for val/iou
log_images: 4                  # validation image rows: true | generated occupancy
