# @package _global_
# `debug=overfit`: train on one repeated batch; the loss should go towards zero.
# Applied after the experiment; the command line wins over it.
debug_preset: overfit
trainer:
  overfit_batches: 1
  max_steps: 300
  val_check_interval: 50
  log_every_n_steps: 10
  num_sanity_val_steps: 0
callbacks:
  model_checkpoint:
    every_n_train_steps: 100
