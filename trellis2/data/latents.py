"""Structured-latent datasets for the shape and material flows: encoding, joining, synthetic data.

* :func:`encode_dataset` runs a frozen SC-VAE encoder over prepared O-Voxel shards and writes latent
  shards (``latent_<name>.npz``: ``feats`` (L, C) float32 on ``coords`` (L, 3) = ``unique(coords // 16)``,
  ``ss_<name>.npy`` occupancy, the prompt views) with ``latent_<name>_stats.json`` beside them: per-channel
  mean and standard deviation over the training split, the normalisation of the flows
  (``tools/encode_latents.py`` is its command line).
* :func:`join_latents` merges the latents of several such folders (same source, same keys) into one, e.g.
  ``shape_512`` and ``material_512`` for the material flow, which reads both per sample (its coords must
  be equal). The statistics files are copied.
* :func:`make_synthetic_latents` makes a small latent dataset from procedural assets and randomly
  initialised SC-VAE encoders (smoke runs and ``debug=fast``).

The ``latent`` data module (:class:`~trellis2.data.datamodules.LatentDataModule`) reads the result.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import time
from pathlib import Path
from typing import Iterator, Mapping, Optional, Sequence

import numpy as np
import torch

from . import format as fmt
from .datamodules import OVoxelDecoder, collate_ovoxel, materialize
from .shards import ShardWriter, list_shards, read_manifest, write_manifest
from .stream import SkipStats, iter_shard_samples
from trellis2.models.scvae import SCVAEEncoder, encode_shape_features

__all__ = ["LatentStats", "encode_dataset", "join_latents", "make_synthetic_latents", "stats_path"]

log = logging.getLogger(__name__)


def stats_path(folder: str | Path, name: str) -> Path:
    """The statistics file of latent ``name`` in a latent dataset folder."""
    return Path(folder) / f"latent_{name}_stats.json"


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
    stats_file = stats_path(output, name)
    payload = {"name": name, "kind": kind, "resolution": resolution, "latent_resolution": resolution // factor,
               "ss_resolution": ss_resolution, "split": stats_split}
    if stats_split in counts:
        payload.update(latent_stats.result())
    stats_file.write_text(json.dumps(payload, indent=2))
    return {"samples": counts, "skipped": skipped, "stats": str(stats_file), "seconds": time.perf_counter() - start}


def _pending_lookup(stream: Iterator[dict], pending: dict, key: str, where: str) -> dict:
    """The sample ``key`` of an aligned stream (samples met on the way are kept in ``pending``)."""
    if key in pending:
        return pending.pop(key)
    for raw in stream:
        if raw["__key__"] == key:
            return raw
        pending[raw["__key__"]] = raw
    raise KeyError(f"join_latents: {where} has no sample {key!r}")


def join_latents(primary: str | Path, others: Sequence[str | Path], output: str | Path, *,
                 splits: Sequence[str] = ("train", "val"), progress: bool = True) -> dict:
    """One latent dataset holding every latent of ``primary`` and ``others`` per sample.

    Each sample of ``primary`` keeps its fields (latents, occupancy, views, meta) and gets the ``latent_*``
    fields of the sample with the same key in each other folder; manifest rows get their
    ``num_tokens_*`` / ``has_ss_*`` columns; the ``latent_*_stats.json`` files are copied. Folders encoded
    from the same source keep its order, so the walk is a streaming zip (out-of-order samples are buffered).
    Samples missing from any other folder are left out (counted in the summary)."""
    from tqdm import tqdm

    primary, output = Path(primary), Path(output)
    others = [Path(o) for o in others]
    if (output / "manifest.json").exists() or (output / "manifest.parquet").exists():
        raise FileExistsError(f"{output} already holds a manifest; choose another output or delete it")
    rows = {r["key"]: r for r in read_manifest(primary)}
    other_rows = [{r["key"]: r for r in read_manifest(o)} for o in others]
    records, counts, missing = [], {}, 0
    for split in splits:
        shards = [str(p) for p in list_shards(primary, split)]
        if not shards:
            continue
        stats = SkipStats()
        streams = [iter_shard_samples([str(p) for p in list_shards(o, split)], stats) for o in others]
        pending: list[dict] = [{} for _ in others]
        bar = tqdm(desc=f"join {split}", unit="sample", disable=not progress)
        with ShardWriter(output, split) as writer:
            for raw in iter_shard_samples(shards, stats):
                key = raw["__key__"]
                members = {k: v for k, v in raw.items() if not k.startswith("__")}
                meta = json.loads(raw[fmt.META]) if fmt.META in raw else {}
                row = dict(rows.get(key, {}))
                try:
                    extra = [_pending_lookup(s, p, key, str(o)) for s, p, o in zip(streams, pending, others)]
                except KeyError as exc:
                    log.warning("%s", exc)
                    missing += 1
                    continue
                for raw_o, rows_o in zip(extra, other_rows):
                    members.update({k: v for k, v in raw_o.items() if k.startswith("latent_")})
                    cols = {k: v for k, v in rows_o.get(key, {}).items() if k.startswith(("num_tokens_", "has_ss_"))}
                    row.update(cols)
                    meta.update(cols)
                members[fmt.META] = fmt.encode_json(meta)
                for k in ("shard", "split", "sample_bytes", "key"):
                    row.pop(k, None)
                writer.write(key, members, row)
                counts[split] = counts.get(split, 0) + 1
                bar.update(1)
        records += [r for path in writer.committed
                    for r in json.loads(path.with_name(path.name[:-4] + ".index.json").read_text())["samples"]]
        bar.close()
    if not records:
        raise ValueError(f"join_latents: no samples joined from {primary} and {[str(o) for o in others]}")
    write_manifest(output, records)
    for folder in [primary, *others]:
        for stats_file in folder.glob("latent_*_stats.json"):
            shutil.copyfile(stats_file, output / stats_file.name)
    return {"samples": counts, "missing": missing}


def make_synthetic_latents(output: str | Path, *, num: int = 4, seed: int = 0, resolution: int = 64,
                           kinds: Sequence[str] = ("shape",), encoder_preset: str = "tiny", num_views: int = 2,
                           view_size: int = 64, val_fraction: float = 0.5, workers: int = 1,
                           asset_kinds: Optional[Sequence[str]] = None, progress: bool = False) -> dict:
    """A latent dataset at ``output`` from ``num`` procedural assets (:mod:`trellis2.data.synthetic`),
    prepared at ``resolution`` with ``num_views`` prompt views and encoded by randomly initialised (seeded)
    ``encoder_preset`` SC-VAE encoders; latent names ``<kind>_<resolution>`` for each of ``kinds``."""
    from trellis2.models.scvae import build_preset

    from .prepare import PrepareConfig, prepare
    from .synthetic import generate

    output = Path(output)
    unknown = sorted(set(kinds) - {"shape", "material"})
    if not kinds or unknown:
        raise ValueError(f"make_synthetic_latents: kinds must be shape and/or material, got {list(kinds)}")
    assets = output.parent / (output.name + "_assets")
    ovoxels = output.parent / (output.name + "_ovoxel")
    if not (ovoxels / "manifest.json").is_file():
        generate(assets, int(num), int(seed), asset_kinds)
        summary = prepare(PrepareConfig(inputs=[str(assets)], output=str(ovoxels), resolutions=[int(resolution)],
                                        num_views=int(num_views), view_size=int(view_size),
                                        val_fraction=float(val_fraction), workers=int(workers), progress=progress))
        if summary["total_samples"] == 0:
            raise RuntimeError(f"synthetic data preparation produced no samples; see {ovoxels / 'failures.jsonl'}")
    folders = []
    for i, kind in enumerate(kinds):
        folder = output if len(kinds) == 1 else output.parent / f"{output.name}_{kind}"
        if not (folder / "manifest.json").is_file():
            torch.manual_seed(int(seed) + i)
            encoder = build_preset(encoder_preset, "encoder")
            encode_dataset(encoder, ovoxels, folder, f"{kind}_{resolution}", int(resolution), kind=kind,
                           progress=progress)
        folders.append(folder)
    if len(folders) > 1:
        return join_latents(folders[0], folders[1:], output, progress=progress)
    return {"samples": {}, "missing": 0}
