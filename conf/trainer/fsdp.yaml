# Fully sharded data parallel (Lightning's FSDPStrategy) for the 1.3 B flow models: parameters,
# gradients and optimizer state are split over all ranks (FULL_SHARD), each DiT block is its own FSDP
# unit and is activation-checkpointed (its activations are recomputed in the backward pass; the DiT's
# own checkpoint_blocks is then switched off). Precision comes from the trainer/precision group as for
# every trainer (the flow experiments choose bf16_mixed): under FSDP `bf16-mixed` becomes FSDP's
# MixedPrecision (bf16 compute and gradient reduction, fp32 sharded master weights and optimizer).
# Launch like `ddp`: plainly (Lightning starts one process per device) or under torchrun/srun with
# trainer.num_nodes=N.
defaults:
  - default
accelerator: auto
devices: ${trellis2.devices_per_node:auto}
num_nodes: ${trellis2.num_nodes:}
strategy:
  _target_: lightning.pytorch.strategies.FSDPStrategy
  sharding_strategy: FULL_SHARD
  # full: rank 0 writes one consolidated .ckpt file (loads anywhere, exports directly);
  # sharded: every rank writes its shard into a .ckpt directory (faster for the 1.3 B models;
  # tools/export_weights.py consolidates it)
  state_dict_type: full
  # which modules become FSDP units / are activation-checkpointed: `blocks` (the block classes each model
  # declares in its `fsdp_units`, e.g. the DiT blocks of trellis2.models.dit) or null (one unit for the whole
  # model / no activation checkpointing)
  auto_wrap_policy: blocks
  activation_checkpointing_policy: blocks
