"""Generation from 1, 2 and 4 views of each asset of a trained tiny generator, in both multi-image modes.

    python tools/bench_multi_image.py RUN [--views 1 2 4] [--modes stochastic multidiffusion] [--json OUT.json]

RUN is the output folder of ``tools/train_tiny_generator.py``. Prints a Markdown table: per asset, the MD of
each generation as a multiple of the shape SC-VAE's reconstruction MD of that asset (and its base-colour PSNR),
then the mean, and the process CPU seconds of one generation per view count and mode; the CPU model beside it.
See :func:`trellis2.recipes.train_tiny.evaluate_generations`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from trellis2.cli import run_main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="output folder of tools/train_tiny_generator.py")
    parser.add_argument("--views", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--modes", nargs="+", help="multi-image modes (default: stochastic multidiffusion)")
    parser.add_argument("--assets", type=int, nargs="*", help="asset indices (default: all)")
    parser.add_argument("--seed", type=int, help="generation seed (default: the run's)")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    # after the arguments: --help answers without loading torch
    from trellis2.flow.samplers import MULTI_MODES
    from trellis2.recipes.train_tiny import evaluate_generations, generation_table
    from trellis2.sparse.cpu import cpu_model

    modes = args.modes or list(MULTI_MODES)
    bad = [m for m in modes if m not in MULTI_MODES]
    if bad:
        print(f"bench_multi_image: --modes {bad}: not among {list(MULTI_MODES)}", file=sys.stderr)
        return 2

    try:
        result = evaluate_generations(args.run, assets=args.assets, view_counts=args.views, modes=modes,
                                      seed=args.seed)
    except (FileNotFoundError, ValueError) as exc:
        print(f"bench_multi_image: {exc}", file=sys.stderr)
        return 2
    print(f"CPU: {cpu_model()}; torch threads {result['config']['threads']}; run {args.run}, seed {result['seed']}")
    print(generation_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    run_main(main)
