# Primary config of `python -m trellis2.train`. Pick a recipe with `+experiment=NAME`
# (conf/experiment/NAME.yaml); override anything on the command line, e.g. `trainer.max_steps=10`.
# Plugins (data, model, system, trellis2 callbacks) are chosen by registry name (`name: ...`);
# only Lightning's own objects (trainer, loggers, Lightning callbacks) use `_target_`.
defaults:
  - _self_
  - data: null           # a DATAMODULES config (name: ...), usually chosen by the experiment
  - model: null          # a MODELS config handed to the system
  - system: null         # a SYSTEMS config (the LightningModule)
  - trainer: default
  - trainer/precision: fp32
  - logger: csv
  - callbacks: default
  - paths: default
  - finetune: none      # none | full | lora (conf/finetune/): what of the model trains
  - experiment: null     # `+experiment=NAME` (or `experiment=NAME`): a recipe, # @package _global_
  - debug: null          # fast | overfit | profile: a preset applied after the experiment
  # the experiment's own part of a debug preset: conf/debug_setup/<preset>/<experiment>.yaml (optional);
  # the command line is applied after all of these, so it always wins
  - optional debug_setup@_global_: ${debug}/${experiment}

task_name: train         # output goes to ${paths.log_dir}/${task_name}/runs/<run id>
seed: 0
# Resume: `auto` continues from <output dir>/checkpoints/last.ckpt when it exists (a requeued SLURM
# job or a torchrun restart lands in the same run directory), `null` always starts fresh, or a path.
ckpt_path: auto
# Fine-tune: weights only (no optimizer/step), shape-tolerant, with a report (init_report.json).
# A trellis2 checkpoint, a weights file for the `model` export, or {export name: path}.
init_from: null
init_from_ema: true      # take the EMA weights of a trellis2 checkpoint when it has them
float32_matmul_precision: null   # highest | high | medium (TF32 on Ampere+ with `high`)
print_config: false
summary_metrics: null     # the metrics the run's last line shows, in order (null: the first train/loss and val ones)
tags: []
# Kernels, checked against their registries at start-up (an unknown name lists the known ones) and
# recorded in the run's config.yaml. Per model: `+sparse.per_model.decoder=triton` (export names).
sparse:
  backend: null          # torch | triton | a plugin; null: $TRELLIS2_SPARSE_BACKEND, else torch
  per_model: {}
attention:
  backend: null          # an ATTENTION_BACKENDS name given to models taking `attn_backend`; null: theirs
  per_model: {}
debug_preset: null       # set by the debug preset files (conf/debug/*.yaml) to their name

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/runs/${trellis2.run_id:}
  sweep:
    dir: ${paths.log_dir}/${task_name}/multiruns/${trellis2.run_id:}
    subdir: ${hydra.job.num}
  job:
    name: train          # the run's log file is train.log (Hydra would name it after the entry module, __main__)
  # only rank 0 writes files: the other ranks get no .hydra/ copy and log to the null device
  output_subdir: ${trellis2.rank_zero:.hydra}
  job_logging:
    handlers:
      file:
        filename: ${trellis2.rank_zero_path:${hydra.runtime.output_dir}/${hydra.job.name}.log}
