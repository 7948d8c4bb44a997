"""Train the tiny image-to-3D generator end to end on a CPU and generate from a view of a training asset.

    python tools/train_tiny_generator.py OUT [--steps-scale 1.0] [--steps ss_flow=800 ...] [--lr ss_flow=1e-3 ...]

Exit status 0 when every bound holds (MD ≤ 3× the shape SC-VAE's reconstruction MD and smallest to the
prompted asset, base-colour PSNR ≥ 20 dB), 1 otherwise, 2 for a bad setting or an output folder that
already holds a run (an interrupted one too: delete it or choose another).

Writes OUT/shards (8 synthetic assets with rendered views), OUT/runs/<experiment> (the six trainings),
OUT/latents, OUT/pipeline (``pipeline.yaml`` + exported modules: load with
``ImageTo3DPipeline.from_pretrained``), OUT/generated.glb, OUT/prompt_to_result.png and OUT/summary.json
(per-stage wall and CPU seconds, MD / PSNR figures, verdicts). See :mod:`trellis2.recipes.train_tiny`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from trellis2.cli import run_main


def _pairs(values, what: str, cast, experiments) -> dict:
    out = {}
    for item in values or []:
        name, sep, value = item.partition("=")
        if not sep or name not in experiments:
            raise SystemExit(f"--{what} {item!r}: expected EXPERIMENT=VALUE with EXPERIMENT one of {sorted(experiments)}")
        out[name] = cast(value)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--steps-scale", type=float, default=1.0, help="multiplies every default step count")
    parser.add_argument("--steps", nargs="*", help="EXPERIMENT=STEPS, replacing the scaled default")
    parser.add_argument("--lr", nargs="*", help="EXPERIMENT=LR, replacing the default learning rate")
    parser.add_argument("--num-assets", type=int, default=8)
    parser.add_argument("--prompt-asset", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sampler-steps", type=int, default=12)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: fastest on a busy CPU; 0: as is)")
    args = parser.parse_args(argv)
    # after the arguments: --help answers without loading torch, Lightning and the models
    from trellis2.recipes.train_tiny import DEFAULT_STEPS, TinyGeneratorConfig, train_tiny_generator

    cfg = TinyGeneratorConfig(num_assets=args.num_assets, seed=args.seed, steps_scale=args.steps_scale,
                              steps=_pairs(args.steps, "steps", int, DEFAULT_STEPS),
                              lr=_pairs(args.lr, "lr", float, DEFAULT_STEPS),
                              sampler_steps=args.sampler_steps, prompt_asset=args.prompt_asset,
                              threads=args.threads or None)
    try:
        summary = train_tiny_generator(args.out_dir, cfg)
    except (FileExistsError, ValueError) as exc:  # a used output folder, a bad setting: the reason, no traceback
        print(f"train_tiny_generator: {exc}", file=sys.stderr)
        return 2
    keys = ("total_wall_s", "total_cpu_s", "md_prompted", "scvae_recon_md_prompted", "md_ratio_to_recon",
            "md_to_each_asset", "base_color_psnr_db", "verdicts")
    print(json.dumps({k: summary[k] for k in keys}, indent=2))
    return 0 if summary["verdicts"]["all"] else 1


if __name__ == "__main__":
    run_main(main)
