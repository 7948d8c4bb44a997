# @package _global_
# `debug=profile`: 30 steps with Lightning's simple profiler; report in <output dir>/fit-profile.txt.
# Applied after the experiment; the command line wins over it.
debug_preset: profile
trainer:
  max_steps: 30
  val_check_interval: ${trainer.max_steps}
  limit_val_batches: 2
  log_every_n_steps: 5
  profiler:
    _target_: lightning.pytorch.profilers.SimpleProfiler
    dirpath: ${paths.output_dir}
    filename: profile
callbacks:
  throughput:
    log_every_n_steps: 5
