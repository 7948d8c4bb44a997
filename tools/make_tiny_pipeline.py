"""Write a complete random-weight image-to-3D pipeline in the official layout (tests, demos).

    python tools/make_tiny_pipeline.py OUT_DIR [--seed 0] [--steps 12] [--size tiny|small] \
        [--adapted DIR [--adapted-stages shape_slat,tex_slat]]

then ``python -m trellis2.generate image=IMG pipeline=OUT_DIR output=OUT``, or for texturing
``python -m trellis2.generate mesh=MESH image=IMG pipeline=OUT_DIR output=OUT``. ``--adapted DIR`` also writes
``DIR/pipeline.yaml`` over OUT_DIR with random LoRA adapters on the flows of the given stages (``lora_scale.<stage>=``
of generate, the demo's sliders). See :mod:`trellis2.pipelines.tiny`.
"""

from __future__ import annotations

import argparse

from trellis2.cli import run_main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=12, help="sampling steps of every stage")
    parser.add_argument("--texturing-resolution", type=int, default=None,
                        help="O-Voxel resolution of texturing_pipeline.json (default: the tiny pipeline's)")
    parser.add_argument("--size", default="tiny",
                        help="model sizes: tiny (tests, demos) or small (the small model presets, for timings)")
    parser.add_argument("--adapted", default=None, help="also write a pipeline.yaml over OUT_DIR with LoRA adapters here")
    parser.add_argument("--adapted-stages", default="shape_slat", help="comma-separated stages given adapters")
    args = parser.parse_args(argv)
    from trellis2.pipelines.release import STAGES
    from trellis2.pipelines.tiny import SIZES, make_tiny_adapted_pipeline, make_tiny_pipeline  # --help skips torch

    if args.size not in SIZES:
        parser.error(f"argument --size: invalid choice: {args.size!r} (choose from {', '.join(SIZES)})")
    extra = {} if args.texturing_resolution is None else {"texturing_resolution": args.texturing_resolution}
    stages = tuple(s for s in args.adapted_stages.split(",") if s)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        parser.error(f"argument --adapted-stages: unknown stage(s) {unknown} (known: {', '.join(STAGES)})")
    print(make_tiny_pipeline(args.out_dir, seed=args.seed, steps=args.steps, size=args.size, **extra))
    if args.adapted is not None:
        print(make_tiny_adapted_pipeline(args.out_dir, args.adapted, stages=stages, seed=args.seed))
    return 0


if __name__ == "__main__":
    run_main(main)
