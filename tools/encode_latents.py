"""Encode prepared O-Voxel shards into latent shards for the flow stages (a CLI over
:func:`trellis2.data.encode.encode_dataset`; see that module for the files written).

    python tools/encode_latents.py --encoder outputs/scvae_stage2/runs/<run>/checkpoints/last.ckpt \
        --data data/shards --resolution 512 --output data/latents --name shape_512
    python tools/encode_latents.py --ss-encoder ckpts/ss_enc_conv3d_16l8_fp16.safetensors \
        --data data/shards --resolution 1024 --output data/ss_latents --ss-name ss_enc_64

Per sample: ``latent_{name}.npz`` (SC-VAE latent tokens) and ``ss_{name}.npy`` (occupancy at the latent
grid) with ``--encoder``; ``ss_{ss_name}.npy`` (the 8×16³ sparse-structure latent of the 64³ occupancy)
with ``--ss-encoder``; per-channel statistics ``latent_{name}_stats.json`` / ``ss_{ss_name}_stats.json``
over the training split beside them; the prompt views unless ``--no-views``.

``--encoder`` takes a trellis2 training checkpoint (``.ckpt``; EMA weights unless ``--raw``), an
exported ``encoder.safetensors`` with its ``encoder.json`` (``tools/export_weights.py``), or an
official weights file together with ``--preset paper`` (or ``tiny``/``small``). ``--ss-encoder`` takes
an ``ss_vae`` checkpoint, an export, or the official ``ss_enc_conv3d_16l8_fp16.safetensors`` beside its
``.json``. ``--kind material`` encodes the PBR attributes instead of the shape.
"""

from __future__ import annotations

import argparse
import json
from typing import Optional

from trellis2.cli import run_main


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", default=None, help="trellis2 .ckpt, exported encoder.safetensors, or official weights (+ --preset)")
    p.add_argument("--preset", default=None, help="architecture of official weights: paper | small | tiny")
    p.add_argument("--raw", action="store_true", help="use the raw (non-EMA) weights of a training checkpoint")
    p.add_argument("--data", required=True, help="prepared O-Voxel dataset folder (shards + manifest)")
    p.add_argument("--resolution", type=int, required=True, help="O-Voxel resolution to encode (e.g. 512)")
    p.add_argument("--output", required=True, help="folder for the latent shards")
    p.add_argument("--name", default=None, help="latent name, e.g. shape_512 (fields latent_<name>, ss_<name>)")
    p.add_argument("--kind", choices=("shape", "material"), default="shape")
    p.add_argument("--ss-encoder", default=None, help="sparse-structure VAE encoder: ss_vae .ckpt, export or official file")
    p.add_argument("--ss-name", default="ss_enc_64", help="SS latent name (field ss_<ss-name>)")
    p.add_argument("--ss-grid", type=int, default=64, help="occupancy grid of the SS encoder")
    p.add_argument("--splits", nargs="+", default=["train", "val"])
    p.add_argument("--stats-split", default="train")
    p.add_argument("--ss-resolution", type=int, default=None, help="occupancy grid size (default: latent grid)")
    p.add_argument("--max-voxels", type=int, default=1_000_000, help="voxel budget of one encoder batch")
    p.add_argument("--no-views", action="store_true", help="do not copy the prompt views")
    p.add_argument("--device", default=None, help="cuda | cpu (default: cuda when available)")
    args = p.parse_args(argv)
    if args.encoder is None and args.ss_encoder is None:
        p.error("give --encoder and/or --ss-encoder")
    if args.encoder is not None and args.name is None:
        p.error("--encoder needs --name")
    import torch  # after the arguments: --help answers without loading torch and the models

    from trellis2.data.encode import encode_dataset
    from trellis2.models.loading import load_model
    from trellis2.models.scvae import SCVAEEncoder
    from trellis2.models.ss_vae import SSVAEEncoder

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    encoder = ss_encoder = None
    if args.encoder and args.preset:  # official weights: no config beside them
        encoder = load_model({"name": "scvae_encoder", "preset": args.preset}, weights=args.encoder, what="--encoder")
    elif args.encoder:
        encoder = load_model(args.encoder, export="encoder", use_ema=not args.raw, expect=SCVAEEncoder, what="--encoder")
    if args.ss_encoder:
        ss_encoder = load_model(args.ss_encoder, export="encoder", use_ema=not args.raw, expect=SSVAEEncoder,
                                what="--ss-encoder")
    summary = encode_dataset(
        encoder, args.data, args.output, args.name, args.resolution, ss_encoder=ss_encoder, ss_name=args.ss_name,
        ss_grid=args.ss_grid, kind=args.kind, splits=tuple(args.splits), stats_split=args.stats_split,
        ss_resolution=args.ss_resolution, max_voxels=args.max_voxels, copy_views=not args.no_views, device=device,
    )
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    run_main(main)
