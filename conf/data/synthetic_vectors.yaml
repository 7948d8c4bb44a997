# Spine test fixture: deterministic synthetic regression pairs (trellis2/recipes/synthetic_vectors.py).
name: synthetic_vectors
in_dim: 8
out_dim: 4
num_train: 512
num_val: 64
batch_size: 16
seed: ${seed}
noise: 0.0
num_workers: 0
