# @package _global_
# Quickstart: the tiny shape SC-VAE (1.4 M + 3.3 M parameters, same topology as the paper's) fitted to 16
# procedural PBR assets at 64³, on a CPU in a few minutes. The sample data is generated and prepared
# automatically on the first run (data/synthetic_shards). Writes checkpoints, metrics (csv, summary.json)
# and reconstructed GLBs + labelled pictures under outputs/quickstart/runs/<run>/; the last line names
# the picture. Then `+experiment=quickstart_stage2` continues at 128³ with the render losses.
#   python -m trellis2.train +experiment=quickstart
# Validation reconstructs assets it trains on (data.val_split: train): 16 assets teach a VAE to
# reproduce them, not to generalise (that takes a real dataset: +experiment=scvae_stage1).
defaults:
  - override /data: synthetic
  - override /model: scvae_shape_tiny
  - override /system: shape_vae
  - override /trainer: cpu

task_name: quickstart
summary_metrics: [val/structure_iou, val/recon_distance_voxels, val/roundtrip_distance_voxels]
data:
  with_mesh: true              # ground-truth meshes: reconstruction distance in validation
  max_voxels: 20000            # voxel budget of one batch (1-3 assets)
  val_split: train             # the picture and the figures are of assets the run fits
system:
  sample_posterior: false      # fit the posterior mean: a short run reaches a sharp reconstruction
  optimizer:
    lr: 5.0e-3                 # a short run: the tiny model tolerates a 50× higher rate ...
  scheduler:
    name: warmup_cosine        # ... decayed to 0, so the run ends settled rather than mid-oscillation
    total_steps: ${trainer.max_steps}
  loss:
    vertex: 0.1                # 10× the paper's weight: the dual vertices settle within the short run
model:
  decoder:
    resolution: ${data.resolution}   # the decoder's voxel grid
trainer:
  max_steps: 300
  val_check_interval: ${trainer.max_steps}   # once, at the end: the minutes go to training
  limit_val_batches: 4
  log_every_n_steps: 5
callbacks:
  model_checkpoint:
    every_n_train_steps: 150
  ema:
    decay: 0.99
  grad_clip:
    buffer_size: 50
  reconstruction:
    name: scvae_reconstruction
    num_samples: 2
    image_size: 256
