"""What fine-tuning costs, full against LoRA rank 8 and 32, side by side in one run; and the trainable parameters
of the paper-size flows per LoRA rank and target set.

    python tools/bench_finetune.py [--preset small] [--tokens 1024] [--steps 3] [--threads 1]

Each configuration trains the shape flow a few AdamW steps on random sparse latents in a fresh process (its own
peak memory; see :mod:`trellis2.recipes.finetune_cost`). Columns: trainable parameters, optimiser-state bytes and
checkpoint bytes (and their share of full fine-tuning's), min step time, peak RSS. The second table counts on the
meta device (no memory) the trainable parameters of the three paper-size flows.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from trellis2.cli import run_main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", help="model preset of the timed runs")
    parser.add_argument("--tokens", type=int, default=1024, help="latent tokens per step")
    parser.add_argument("--steps", type=int, default=3, help="timed steps after one warm-up")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, help="also write both tables here")
    args = parser.parse_args(argv)
    from trellis2.recipes.finetune_cost import METHODS, isolated_costs, trainable_counts
    from trellis2.sparse.cpu import cpu_model

    print(f"CPU: {cpu_model()}; {args.threads} thread(s); shape_flow preset {args.preset}, {args.tokens} tokens, "
          f"min of {args.steps} steps")
    rows = isolated_costs(tuple(METHODS), preset=args.preset, tokens=args.tokens, steps=args.steps,
                          threads=args.threads)
    full = next(r for r in rows if r["method"] == "full")
    print("| method | trainable | optimizer state | (of full) | checkpoint | (of full) | step s | (× full) | peak RSS MB |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['method']} | {r['trainable']:,} | {r['optimizer_state_bytes'] / 2**20:.2f} MiB | "
              f"{r['optimizer_state_bytes'] / full['optimizer_state_bytes']:.2%} | {r['checkpoint_bytes'] / 2**20:.2f} MiB | "
              f"{r['checkpoint_bytes'] / full['checkpoint_bytes']:.2%} | {r['step_s']:.3f} | "
              f"{r['step_s'] / full['step_s']:.2f} | {r['peak_rss_mb']:.0f} |")
    counts = [trainable_counts(model) for model in ("ss_flow", "shape_flow", "material_flow")]
    print("\n| paper-size flow (total) | targets | " + " | ".join(f"rank {r}" for r in (8, 16, 32, 64)) + " |")
    print("|---|---|" + "---:|" * 4)
    for c in counts:
        for targets in sorted({tuple(r["targets"]) for r in c["rows"]}, key=len):
            cells = [r for r in c["rows"] if tuple(r["targets"]) == targets]
            print(f"| {c['model']} ({c['total'] / 1e9:.3f} B) | {'+'.join(targets)} | "
                  + " | ".join(f"{r['trainable'] / 1e6:.2f} M ({r['trainable'] / c['total']:.2%})" for r in cells) + " |")
    if args.json:
        args.json.write_text(json.dumps({"runs": rows, "paper": counts}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    run_main(main)
