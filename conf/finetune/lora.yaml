# LoRA fine-tuning through `peft`: the base weights (`init_from`) are frozen; low-rank adapters on the
# `targets` train (fp32), and only they are in the optimizer, the EMA, the gradient clipping and the
# checkpoints (with a hash of the base weights that a resume checks). At its end the run writes
# adapters/<module>/{adapter_config.json,adapter_model.safetensors} (PEFT's format) into its run directory.
#   python -m trellis2.train +experiment=shape_flow_512 finetune=lora finetune.rank=16 init_from=BASE
mode: lora
rank: 32
alpha: 32                # the update is scaled by alpha / rank
dropout: 0.0             # > 0 draws from the global RNG: a resumed run is then no longer bit-exact
# module names (a name matches every module whose path ends with it, e.g. every block's) or the groups
# `attention` (self_attn.to_qkv, self_attn.to_out, cross_attn.to_q, cross_attn.to_kv, cross_attn.to_out),
# `mlp` (mlp.mlp.0, mlp.mlp.2) and `adaln` (adaLN_modulation.1): finetune.targets=[attention,mlp]
targets: [attention]
