# Shape SC-VAE, stage 1 (trellis2/systems/scvae.py): direct losses on the teacher-forced decode.
name: shape_vae
optimizer:
  name: AdamW
  lr: 1.0e-4
  weight_decay: 0.0
scheduler: null
grad_checkpointing: null       # null keeps the model config's per-stage use_checkpoint
seed: ${seed}
expect_init_from: false
val_max_voxels: 4000000        # voxel budget of the unguided (inference) decode in validation
sample_posterior: true         # false: decode the posterior mean in training (short tiny CPU fits)
loss:
  vertex: 1.0e-2               # MSE of the dual vertices
  flag: 0.1                    # BCE of the 3 edge flags (fp32)
  subdivision: 0.1             # BCE of the child masks, per up level (summed over levels)
  kl: 1.0e-6
render: null                   # stage 1: no render losses (see shape_vae_stage2)
