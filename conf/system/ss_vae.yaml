# Sparse-structure VAE (trellis2/systems/ss_vae.py): official SparseStructureVaeTrainer settings of the
# TRELLIS v1 config `ss_vae_conv3d_16l8_fp16` (TRELLIS.2 ships no SS-VAE training config).
name: ss_vae
optimizer:
  name: AdamW
  lr: 1.0e-4
  weight_decay: 0.0
scheduler: null
grad_checkpointing: null       # null keeps the model config's use_checkpoint
seed: ${seed}
sample_posterior: true         # false: decode the posterior mean in training (short tiny CPU fits)
loss:
  type: dice                   # dice | bce | l1 | dice_bce (official: dice, over the whole batch, smoothing 1;
                               # dice_bce = dice + bce, not official)
  kl: 1.0e-3                   # official lambda_kl
