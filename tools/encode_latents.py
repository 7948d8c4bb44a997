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
import re
import sys
import time
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trellis2.data import format as fmt  # noqa: E402
from trellis2.data.datamodules import OVoxelDecoder, collate_ovoxel, materialize  # noqa: E402
from trellis2.data.shards import ShardWriter, list_shards, read_manifest, write_manifest  # noqa: E402
from trellis2.data.stream import SkipStats, iter_shard_samples  # noqa: E402
from trellis2.models.scvae import SCVAEEncoder, encode_shape_features  # noqa: E402

__all__ = ["load_encoder", "encode_dataset", "LatentStats", "main"]


# --------------------------------------------------------------------------------------------------
def load_encoder(path: str | Path, preset: Optional[str] = None, use_ema: bool = True) -> SCVAEEncoder:
    """The SC-VAE encoder from a training checkpoint, an export or an official weights file."""
    from trellis2.models.build import build
    from trellis2.models.scvae import load_official_weights
    from trellis2.registry import MODELS
    from trellis2.utils.weights import CHECKPOINT_META_KEY, load_exported_model, module_state_from_checkpoint, read_checkpoint

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"encoder weights not found: {path}")
    if preset is not None:
        enc = build("scvae_encoder", preset)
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


class LatentStats:
    """Running per-channel sums (float64) for mean / standard deviation."""

    def __init__(self, channels: int):
        self.count = 0
        self.sum = np.zeros(channels, np.float64)
        self.sq = np.zeros(channels, np.float64)

    def update(self, feats: np.ndarray) -> None:
        f = feats.astype(np.float64)
        self.count += len(f)
        self.sum += f.sum(0)
        self.sq += (f * f).sum(0)

    def result(self) -> dict:
        if self.count == 0:
            raise ValueError("no latents were encoded in the statistics split")
        mean = self.sum / self.count
        var = np.maximum(self.sq / self.count - mean * mean, 0.0)
        return {"count": int(self.count), "mean": mean.tolist(), "std": np.sqrt(var).tolist()}


def _occupancy(coords: torch.Tensor, resolution: int, grid: int) -> np.ndarray:
    if resolution % grid:
        raise ValueError(f"--ss-resolution {grid} must divide the O-Voxel resolution {resolution}")
    cell = torch.div(coords.to(torch.int64), resolution // grid, rounding_mode="floor")
    occ = np.zeros((grid, grid, grid), np.uint8)
    c = cell.numpy()
    occ[c[:, 0], c[:, 1], c[:, 2]] = 1
    return occ


def _batches(raws: Iterator[dict], decode: OVoxelDecoder, max_voxels: int, stats: SkipStats) -> Iterator[list]:
    group, size = [], 0
    for raw in raws:
        try:
            sample = decode(raw)
        except Exception as exc:  # noqa: BLE001 - a corrupt sample is counted and skipped
            stats.note("sample", f"{type(exc).__name__}: {str(exc)[:200]}")
            continue
        n = int(sample["coords"].shape[0])
        if group and size + n > max_voxels:
            yield group
            group, size = [], 0
        group.append((raw, sample))
        size += n
    if group:
        yield group


@torch.no_grad()
def encode_dataset(
    encoder: SCVAEEncoder,
    data: str | Path,
    output: str | Path,
    name: str,
    resolution: int,
    *,
    kind: str = "shape",
    splits: tuple[str, ...] = ("train", "val"),
    stats_split: str = "train",
    ss_resolution: Optional[int] = None,
    max_voxels: int = 1_000_000,
    copy_views: bool = True,
    device: str = "cpu",
    progress: bool = True,
) -> dict:
    """Encode every sample of ``splits``; returns a summary (counts, stats path, seconds)."""
    from tqdm import tqdm

    if kind not in ("shape", "material"):
        raise ValueError(f"kind must be 'shape' or 'material', got {kind!r}")
    if not re.fullmatch(r"[A-Za-z0-9_]+", name):
        raise ValueError(f"latent name must be alphanumeric/underscore (it becomes a field name), got {name!r}")
    data, output = Path(data), Path(output)
    if (output / "manifest.json").exists() or (output / "manifest.parquet").exists():
        raise FileExistsError(f"{output} already holds a manifest; choose another --output or delete it")
    factor = encoder.downsample_factor
    if resolution % factor:
        raise ValueError(f"resolution {resolution} is not divisible by the encoder's downsampling factor {factor}")
    ss_resolution = ss_resolution or resolution // factor
    rows_by_key = {r["key"]: r for r in read_manifest(data)}
    encoder = encoder.to(device).eval()
    decode = OVoxelDecoder(resolution, with_material=kind == "material", with_mesh=False)
    latent_stats = LatentStats(encoder.latent_channels)
    records, counts, skipped = [], {}, 0
    start = time.perf_counter()
    for split in splits:
        shards = [str(p) for p in list_shards(data, split)]
        if not shards:
            continue
        total = sum(1 for r in rows_by_key.values() if r.get("split") == split)
        stats = SkipStats()
        bar = tqdm(total=total, desc=f"encode {split}", unit="sample", disable=not progress)
        with ShardWriter(output, split) as writer:
            for group in _batches(iter_shard_samples(shards, stats), decode, max_voxels, stats):
                batch = materialize(collate_ovoxel([s for _, s in group]))
                x = batch["material"] if kind == "material" else batch["shape"]
                x = x.to(device)
                if kind == "shape":
                    x = x.replace(encode_shape_features(x.feats[:, :3], x.feats[:, 3:6] > 0.5))
                latent = encoder(x, sample_posterior=False).latent
                for (raw, sample), sl in zip(group, latent.layout):
                    feats = latent.feats[sl].float().cpu().numpy()
                    coords = latent.coords[sl, 1:].cpu().numpy().astype(np.int32)
                    members = {
                        fmt.latent_field(name): fmt.encode_npz({"feats": feats, "coords": coords}),
                        fmt.ss_field(name): fmt.encode_npy(_occupancy(sample["coords"], resolution, ss_resolution)),
                    }
                    row = dict(rows_by_key.get(raw["__key__"], {}))
                    meta = json.loads(raw[fmt.META]) if fmt.META in raw else {}
                    meta.update({f"num_tokens_{name}": len(feats), f"has_ss_{name}": True})
                    members[fmt.META] = fmt.encode_json(meta)
                    if copy_views:
                        for field in fmt.view_fields(raw) + ([fmt.VIEWS] if fmt.VIEWS in raw else []):
                            members[field] = raw[field]
                    for k in ("shard", "split", "sample_bytes", "key"):
                        row.pop(k, None)
                    row.update({f"num_tokens_{name}": len(feats), f"has_ss_{name}": True})
                    writer.write(raw["__key__"], members, row)
                    if split == stats_split:
                        latent_stats.update(feats)
                    counts[split] = counts.get(split, 0) + 1
                bar.update(len(group))
        # the writer commits its last shard on close: read the manifest rows from the shard indexes after it
        records += [r for path in writer.committed for r in json.loads(path.with_name(path.name[:-4] + ".index.json").read_text())["samples"]]
        bar.close()
        skipped += stats.samples + stats.shard_errors
    if not records:
        raise ValueError(f"no samples were encoded from {data} (splits {list(splits)})")
    write_manifest(output, records)
    stats_path = output / f"latent_{name}_stats.json"
    payload = {"name": name, "kind": kind, "resolution": resolution, "latent_resolution": resolution // factor,
               "ss_resolution": ss_resolution, "split": stats_split}
    if stats_split in counts:
        payload.update(latent_stats.result())
    stats_path.write_text(json.dumps(payload, indent=2))
    return {"samples": counts, "skipped": skipped, "stats": str(stats_path), "seconds": time.perf_counter() - start}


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
