"""Write a complete random-weight image-to-3D pipeline in the official layout (tests, demos).

    python tools/make_tiny_pipeline.py OUT_DIR [--seed 0] [--steps 12]

then ``python -m trellis2.generate image=IMG pipeline=OUT_DIR output=OUT``. See
:mod:`trellis2.pipelines.tiny`.
"""

from __future__ import annotations

import argparse

from trellis2.pipelines.tiny import make_tiny_pipeline


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=12, help="sampling steps of every stage")
    args = parser.parse_args(argv)
    print(make_tiny_pipeline(args.out_dir, seed=args.seed, steps=args.steps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
