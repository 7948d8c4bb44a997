"""Merge LoRA adapters into their base weights: full weights in the base's own layout (``OUT.json`` +
``OUT.safetensors``, the base's keys and dtypes), loadable like the base (``trellis2.models.load_model``, the
pipelines, the official code for an official base).

    python tools/merge_lora.py ckpts/slat_flow_img2shape_dit_1_3B_512_bf16.safetensors \\
        outputs/shape_flow_512/runs/<run>/adapters/model merged/shape_flow_512_lora

BASE is ``<x>.json`` / ``<x>.safetensors`` (a trellis2 export or an official checkpoint), ADAPTER an adapter folder
(``adapter_config.json`` + ``adapter_model.safetensors``: what a ``finetune=lora`` run writes into
``<run dir>/adapters/<module>/``, or ``tools/export_weights.py`` exports from its checkpoints). The base must be
the one the adapters were trained on (the hash their metadata records); ``--skip-base-check`` merges anyway.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from trellis2.cli import run_main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("base", type=Path, help="base weights: <x>.json or <x>.safetensors")
    parser.add_argument("adapter", type=Path, help="adapter folder (adapter_config.json + adapter_model.safetensors)")
    parser.add_argument("out", type=Path, help="output path without suffix (writes OUT.json + OUT.safetensors)")
    parser.add_argument("--skip-base-check", action="store_true",
                        help="merge although the base does not hash as the adapters' metadata records")
    args = parser.parse_args(argv)

    # after the arguments: --help answers without loading torch and the library
    from trellis2.models.adapters import merge_adapter

    try:
        written = merge_adapter(args.base, args.adapter, args.out, check_base=not args.skip_base_check)
    except (FileNotFoundError, KeyError, ValueError) as exc:  # a FinetuneError is a ValueError
        print(f"merge_lora: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    run_main(main)
