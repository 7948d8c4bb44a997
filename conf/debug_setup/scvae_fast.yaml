# @package _global_
# The part of `debug=fast` shared by the SC-VAE experiments (included by conf/debug_setup/fast/*.yaml):
# a few synthetic 32³ assets made on first use, the `tiny` SC-VAE widths, single-process loading.
# It replaces the experiment's data; `trellis2.train` says so on the console.
data:
  path: ${paths.data_dir}/synthetic_fast_32
  resolution: 32
  synthetic: {num: 4, seed: 0, resolutions: [32], num_views: 0, workers: 1, val_fraction: 0.5}
  max_sample_voxels: null
  max_voxels: 20000
  max_batch_size: 2
  num_workers: 0
  shuffle_buffer: 2
model:
  encoder: {use_checkpoint: false}
  decoder: {use_checkpoint: false}
callbacks:
  reconstruction: {num_samples: 1, image_size: 32, distance_points: 2000}
