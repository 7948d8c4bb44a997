# Spine test fixture: MSE regression with toy_mlp (trellis2/recipes/toy_regression.py).
name: toy_regression
optimizer:
  name: AdamW
  lr: 1.0e-3
  weight_decay: 0.0
scheduler: null
grad_checkpointing: null
seed: ${seed}
loss: mse
