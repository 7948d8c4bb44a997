# @package _global_
# `debug=fast`: every experiment trains 2 steps on a CPU (plus one validation batch and a checkpoint).
# The precision preset is kept (bf16/fp16 autocast run on a CPU too).
# Applied after the experiment; then the experiment's own tiny setup (conf/debug_setup/fast/<experiment>.yaml,
# smaller model and data), then the command line, which always wins: `debug=fast trainer.max_steps=5`
# trains 5 steps. Patches of callbacks the run does not have (e.g. `callbacks=none`) are dropped.
debug_preset: fast
trainer:
  accelerator: cpu
  devices: 1
  num_nodes: 1
  strategy: auto
  max_steps: 2
  val_check_interval: ${trainer.max_steps}
  limit_val_batches: 1
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  accumulate_grad_batches: 1
  enable_progress_bar: false
  enable_model_summary: false
callbacks:
  model_checkpoint:
    every_n_train_steps: ${trainer.max_steps}
  throughput:
    log_every_n_steps: 1
