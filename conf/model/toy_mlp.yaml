# Spine test fixture: a residual MLP (trellis2/recipes/toy_mlp.py). The experiment sets in_dim/out_dim
# from its data (`model.in_dim: ${data.in_dim}`).
name: toy_mlp
in_dim: 8
out_dim: 4
width: 64
depth: 2
grad_checkpointing: false
