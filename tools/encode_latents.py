"""Encode prepared O-Voxel shards into SC-VAE latent shards for the flow stages.

    python tools/encode_latents.py --encoder outputs/scvae_stage2/runs/<run>/checkpoints/last.ckpt \
        --data data/shards --resolution 512 --output data/latents --name shape_512

For every sample of the chosen splits it runs the encoder (eval mode: the posterior mean) and writes a
sample with the same key into ``{output}/{split}-NNNNNN.tar`` holding

* ``latent_{name}.npz`` — ``feats`` (L, C) float32 and ``coords`` (L, 3) int32 (the latent voxels,
  ``unique(coords // 16)``, sorted),
* ``ss_{name}.npy`` — the structure occupancy: a dense uint8 grid (``--ss-resolution``, default the
  latent grid R/16) of the sample's active voxels, the target of the sparse-structure flow,
* ``meta.json`` and, unless ``--no-views``, the prompt views (``views.json``, ``view_*``) copied from
  the source sample,

plus ``manifest.parquet``/``.json`` (the source rows with ``num_tokens_{name}`` and ``has_ss_{name}``)
and ``latent_{name}_stats.json``: per-channel mean and standard deviation of the latents over the
training split (for normalising them in the flow).

``--encoder`` takes a trellis2 training checkpoint (``.ckpt``; EMA weights unless ``--raw``), an
exported ``encoder.safetensors`` with its ``encoder.json`` (``tools/export_weights.py``), or an
official weights file together with ``--preset paper`` (or ``tiny``/``small``).
``--kind material`` encodes the PBR attributes instead of the shape.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trellis2.data.latents import LatentStats, encode_dataset  # noqa: E402
from trellis2.models.scvae import SCVAEEncoder  # noqa: E402

__all__ = ["load_encoder", "encode_dataset", "LatentStats", "main"]


# --------------------------------------------------------------------------------------------------
def load_encoder(path: str | Path, preset: Optional[str] = None, use_ema: bool = True) -> SCVAEEncoder:
    """The SC-VAE encoder from a training checkpoint, an export or an official weights file."""
    from trellis2.models.scvae import build_preset, load_official_weights
    from trellis2.registry import MODELS
    from trellis2.utils.weights import CHECKPOINT_META_KEY, load_exported_model, module_state_from_checkpoint, read_checkpoint

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"encoder weights not found: {path}")
    if preset is not None:
        enc = build_preset(preset, "encoder")
        load_official_weights(enc, path)
        return enc
    if path.suffix == ".safetensors":
        if not path.with_suffix(".json").is_file():
            raise FileNotFoundError(
                f"{path} has no {path.with_suffix('.json').name} next to it: pass --preset for official weights"
            )
        enc = load_exported_model(path)
    else:
        ckpt = read_checkpoint(path)
        exports = (ckpt.get(CHECKPOINT_META_KEY) or {}).get("exports") or {}
        if "encoder" not in exports:
            raise KeyError(f"{path} exports no 'encoder' (it exports {sorted(exports)}); is it an SC-VAE checkpoint?")
        spec = dict(exports["encoder"]["model"])
        enc = MODELS.get(spec.pop("name"))(**spec)
        state, _ = module_state_from_checkpoint(ckpt, exports["encoder"]["prefix"], use_ema=use_ema)
        enc.load_state_dict(state)
    if not isinstance(enc, SCVAEEncoder):
        raise TypeError(f"{path} holds a {type(enc).__name__}, not an SC-VAE encoder")
    return enc


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", required=True, help="trellis2 .ckpt, exported encoder.safetensors, or official weights (+ --preset)")
    p.add_argument("--preset", default=None, help="architecture of official weights: paper | small | tiny")
    p.add_argument("--raw", action="store_true", help="use the raw (non-EMA) weights of a training checkpoint")
    p.add_argument("--data", required=True, help="prepared O-Voxel dataset folder (shards + manifest)")
    p.add_argument("--resolution", type=int, required=True, help="O-Voxel resolution to encode (e.g. 512)")
    p.add_argument("--output", required=True, help="folder for the latent shards")
    p.add_argument("--name", required=True, help="latent name, e.g. shape_512 (fields latent_<name>, ss_<name>)")
    p.add_argument("--kind", choices=("shape", "material"), default="shape")
    p.add_argument("--splits", nargs="+", default=["train", "val"])
    p.add_argument("--stats-split", default="train")
    p.add_argument("--ss-resolution", type=int, default=None, help="occupancy grid size (default: latent grid)")
    p.add_argument("--max-voxels", type=int, default=1_000_000, help="voxel budget of one encoder batch")
    p.add_argument("--no-views", action="store_true", help="do not copy the prompt views")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args(argv)
    encoder = load_encoder(args.encoder, args.preset, use_ema=not args.raw)
    summary = encode_dataset(
        encoder, args.data, args.output, args.name, args.resolution, kind=args.kind, splits=tuple(args.splits),
        stats_split=args.stats_split, ss_resolution=args.ss_resolution, max_voxels=args.max_voxels,
        copy_views=not args.no_views, device=args.device,
    )
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
