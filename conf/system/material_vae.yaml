# Material SC-VAE, stage 1: L1 of the 6 PBR channels on the teacher-forced decode, plus KL.
name: material_vae
optimizer:
  name: AdamW
  lr: 1.0e-4
  weight_decay: 0.0
scheduler: null
grad_checkpointing: null
seed: ${seed}
expect_init_from: false
val_max_voxels: 4000000
sample_posterior: true         # false: decode the posterior mean in training (short tiny CPU fits)
resolution: ${data.resolution}
loss:
  l1: 1.0
  kl: 1.0e-6
render: null
