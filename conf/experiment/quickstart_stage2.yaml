# @package _global_
# Quickstart, stage 2: the quickstart's tiny shape SC-VAE fine-tuned at the next resolution (128³) with the
# render losses of stage 2 (mask, depth, normal with SSIM and LPIPS) on the same procedural assets, on a
# CPU in a few minutes. Starts from the newest finished quickstart run under the same paths.log_dir
# (or init_from=PATH); the normal-map PSNR of the reconstructions is measured before and after.
#   python -m trellis2.train +experiment=quickstart          # first
#   python -m trellis2.train +experiment=quickstart_stage2
defaults:
  - override /data: synthetic
  - override /model: scvae_shape_tiny
  - override /system: shape_vae_stage2
  - override /trainer: cpu

task_name: quickstart_stage2
init_from: ${trellis2.latest_checkpoint:${paths.log_dir}/quickstart/runs,quickstart}
summary_metrics: [eval/normal_psnr, val/structure_iou, val/recon_distance_voxels, val/roundtrip_distance_voxels]
data:
  path: ${oc.select:paths.data_dir,data}/synthetic_shards_128   # the quickstart's assets, prepared at 128³
  resolution: 128
  synthetic: {resolutions: [128]}
  with_mesh: true              # ground-truth meshes for the render losses and the distances
  max_voxels: 40000
  val_split: train             # as the quickstart: the picture shows the assets it fits
system:
  optimizer:
    lr: 2.0e-3                 # a short run: 200× the paper's stage-2 rate, decayed to 0
  scheduler:
    name: warmup_cosine
    total_steps: ${trainer.max_steps}
  render:
    resolution: 128            # of the training renders (the paper's 1024² is GPU work)
    lpips_pretrained: auto     # the VGG16 trunk where its weights are on disk, else a random one (warned)
model:
  decoder:
    resolution: ${data.resolution}
trainer:
  max_steps: 100
  val_check_interval: 100
  limit_val_batches: 1
  log_every_n_steps: 5
callbacks:
  model_checkpoint:
    every_n_train_steps: 100
  ema:
    decay: 0.99
  reconstruction:
    name: scvae_reconstruction
    num_samples: 2
    image_size: 256
  normal_metrics:
    name: reconstruction_metrics
    every_n_steps: 100
    num_samples: 2
    metrics: [normal_maps]
    metric_args: {normal_maps: {resolution: 256, lpips: auto}}
    at_train_start: true       # the stage-1 weights' figure: the summary line shows before → after
    at_train_end: true
    log_images: false
