"""Pre-compute the image-conditioning tokens of every prompt view of a dataset (a copy with ``cond_<name>.npy``).

    python tools/encode_views.py --data data/latents --output data/latents_dinov3 --name dinov3_512
    python tools/encode_views.py --data data/latents --output data/latents_v2 --name dinov2 \
        --conditioner dinov2 --model path/to/dinov2-with-registers-large

Train on them with ``data.cond=<name>`` (``LatentDataModule``) instead of ``data.image_size``. The
conditioner weights are read locally only (a model directory or the Hugging Face cache).
"""

from __future__ import annotations

import argparse
import json
import sys

from trellis2.cli import run_main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="prepared dataset folder with prompt views (shards + manifest)")
    p.add_argument("--output", required=True, help="folder for the copy with features")
    p.add_argument("--name", required=True, help="feature name (field cond_<name>.npy, manifest has_cond_<name>)")
    p.add_argument("--conditioner", default="dinov3", help="IMAGE_CONDITIONERS name (dinov3 | dinov2)")
    p.add_argument("--model", default=None, help="local model directory or Hugging Face repo id (cache only)")
    p.add_argument("--image-size", type=int, default=None, help="crop size (default: the conditioner's)")
    p.add_argument("--splits", nargs="+", default=["train", "val"])
    p.add_argument("--dtype", choices=("float16", "float32"), default="float16", help="stored feature dtype")
    p.add_argument("--batch-size", type=int, default=8, help="views per conditioner call")
    p.add_argument("--device", default=None, help="cuda | cpu (default: cuda when available)")
    args = p.parse_args(argv)

    import torch  # after the arguments: --help answers without loading torch and the library

    from trellis2.data.view_features import encode_view_features
    from trellis2.models.conditioners import ConditionerWeightsNotFoundError, build_conditioner

    spec = {"name": args.conditioner}
    if args.model:
        spec["model"] = args.model
    if args.image_size:
        spec["image_size"] = args.image_size
    try:
        conditioner = build_conditioner(spec)
    except ConditionerWeightsNotFoundError as exc:
        print(f"encode_views: {exc}", file=sys.stderr)
        return 2
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    summary = encode_view_features(conditioner.to(device), args.data, args.output, args.name,
                                   splits=tuple(args.splits), dtype=args.dtype, batch_size=args.batch_size)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    run_main(main)
