# Entries with `name` are trellis2 callbacks (CALLBACKS registry); `_target_` only for Lightning's.
# Disable one with `callbacks.NAME=null`.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.checkpoint_dir}
  filename: "step{step:08d}"
  auto_insert_metric_name: false
  every_n_train_steps: 5000
  save_top_k: -1         # keep every periodic checkpoint (as the official trainer does)
  save_last: link        # last.ckpt -> newest periodic checkpoint (the resume point)
  enable_version_counter: false
  save_on_train_epoch_end: false
ema:
  name: ema
  decay: 0.9999
  evaluate_with_ema: false
  warmup: true           # effective decay min(decay, (1+n)/(10+n)) at update n: meaningful early
grad_clip:
  name: adaptive_grad_clip
  max_norm: 1.0
  percentile: 95.0
  buffer_size: 1000
skip_non_finite:
  name: skip_non_finite
  max_consecutive: 100
  min_loss_scale: 1.0
validation_images:       # images a system draws in validation (e.g. the flows' generated samples) to the loggers
  name: validation_images
throughput:
  name: throughput
  log_every_n_steps: ${trainer.log_every_n_steps}
preemption:
  name: preemption_checkpoint
  dirpath: ${paths.checkpoint_dir}
  signals: [SIGTERM, SIGUSR1]
  requeue_slurm: false
replica_check:
  name: replica_check
  atol: 0.0
progress_bar:            # dropped when trainer.enable_progress_bar is false
  name: step_progress_bar
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
