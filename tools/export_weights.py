"""Export a trellis2 training checkpoint for inference: per exported module ``NAME.safetensors`` (EMA
weights by default) and ``NAME.json`` (the model config, rebuildable through the ``MODELS`` registry).

    python tools/export_weights.py outputs/toy/runs/<id>/checkpoints/last.ckpt exported/
    python tools/export_weights.py last.ckpt exported/ --raw --dtype bf16 --module model

Load with ``trellis2.models.load_model("exported/model.safetensors")`` or fine-tune
from it with ``init_from='{model: exported/model.safetensors}'``.

A checkpoint of a ``finetune=lora`` run holds adapters only: it exports as ``OUT_DIR/adapters/<module>/``
(``adapter_config.json`` + ``adapter_model.safetensors``, PEFT's format, fp32; ``--dtype`` does not apply), the
files the run writes at its end; ``tools/merge_lora.py`` merges them into the base weights.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from trellis2.cli import run_main


DTYPES = {"fp32": "float32", "bf16": "bfloat16", "fp16": "float16"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a Lightning checkpoint written by trellis2.train")
    parser.add_argument("out_dir", type=Path, help="directory for NAME.safetensors + NAME.json")
    parser.add_argument("--raw", action="store_true", help="export the raw weights instead of the EMA")
    parser.add_argument("--module", action="append", dest="modules", help="export only this module (repeatable)")
    parser.add_argument("--dtype", choices=sorted(DTYPES), help="cast floating-point tensors (default: as stored)")
    args = parser.parse_args(argv)

    import torch  # after the arguments: --help answers without loading torch and the library

    from trellis2.models.adapters import export_adapters, is_adapter_checkpoint
    from trellis2.models.weights import export_checkpoint

    dtype = getattr(torch, DTYPES[args.dtype]) if args.dtype else None
    try:
        if is_adapter_checkpoint(args.checkpoint):
            written = export_adapters(args.checkpoint, args.out_dir, use_ema=not args.raw, modules=args.modules)
        else:
            written = export_checkpoint(args.checkpoint, args.out_dir, use_ema=not args.raw, modules=args.modules,
                                        dtype=dtype)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"export_weights: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    run_main(main)
