"""Encoding prepared O-Voxel shards into latent shards for the flow stages (``tools/encode_latents.py``).

For every sample of the chosen splits :func:`encode_dataset` runs the encoders (eval mode: the posterior
mean) and writes a sample with the same key into ``{output}/{split}-NNNNNN.tar`` holding

* with an SC-VAE ``encoder`` and latent ``name``: ``latent_{name}.npz`` — ``feats`` (L, C) float32 and
  ``coords`` (L, 3) int32 (the latent voxels, ``unique(coords // 16)``, sorted) — and ``ss_{name}.npy``,
  the structure occupancy: a dense uint8 grid (``ss_resolution``, default the latent grid R/16) of the
  sample's active voxels;
* with a sparse-structure VAE ``ss_encoder``: ``ss_{ss_name}.npy`` — the SS latent, float32
  (8, 16, 16, 16) for the paper model: the encoder's mean on the ``ss_grid``³ occupancy
  ``unique(coords // (R / ss_grid))`` (official: not normalised), the target of the SS flow;
* ``meta.json`` and, unless ``copy_views`` is off, the prompt views copied from the source sample,

plus ``manifest.parquet``/``.json`` (the source rows with ``num_tokens_{name}``, ``has_ss_{name}``,
``has_ss_{ss_name}``) and, beside every latent set, its per-channel statistics over the training split
(for normalising the latents in the flows): ``latent_{name}_stats.json`` (over latent tokens) and
``ss_{ss_name}_stats.json`` (over all latent cells of all samples).

The encoders come from :func:`trellis2.models.load_model` (a training checkpoint with ``export="encoder"``,
an export, or official weights).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import torch

from trellis2.data import format as fmt
from trellis2.data.datamodules import OVoxelDecoder, collate_ovoxel, materialize
from trellis2.data.occupancy import dense_occupancy, occupancy_cells
from trellis2.data.shards import ShardWriter, list_shards, read_manifest, write_manifest
from trellis2.data.stream import SkipStats, iter_shard_samples
from trellis2.models.scvae import SCVAEEncoder, encode_shape_features
from trellis2.models.ss_vae import SSVAEEncoder

__all__ = ["encode_dataset", "LatentStats"]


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
    occ = dense_occupancy([occupancy_cells(coords, resolution, grid)], grid, dtype=torch.uint8)
    return occ[0, 0].numpy()


def _ss_latents(ss_encoder: SSVAEEncoder, samples: list, resolution: int, grid: int, device, chunk: int = 8) -> list:
    """(C, g, g, g) float32 posterior means of the samples' ``grid``³ occupancies, ``chunk`` grids at a time."""
    out = []
    for i in range(0, len(samples), chunk):
        cells = [occupancy_cells(s["coords"], resolution, grid) for s in samples[i : i + chunk]]
        x = dense_occupancy(cells, grid).to(device)
        out += list(ss_encoder(x).mean.float().cpu().numpy())
    return out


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
    encoder: Optional[SCVAEEncoder],
    data: str | Path,
    output: str | Path,
    name: Optional[str],
    resolution: int,
    *,
    ss_encoder: Optional[SSVAEEncoder] = None,
    ss_name: Optional[str] = None,
    ss_grid: int = 64,
    kind: str = "shape",
    splits: tuple[str, ...] = ("train", "val"),
    stats_split: str = "train",
    ss_resolution: Optional[int] = None,
    max_voxels: int = 1_000_000,
    copy_views: bool = True,
    device: str = "cpu",
    progress: bool = True,
) -> dict:
    """Encode every sample of ``splits`` with the SC-VAE ``encoder`` (latent set ``name``) and/or the
    sparse-structure ``ss_encoder`` (latent set ``ss_name`` on ``ss_grid``³ occupancies); returns a
    summary (counts, stats paths, seconds). See the module docstring for what is written."""
    from tqdm import tqdm

    if encoder is None and ss_encoder is None:
        raise ValueError("encode_dataset needs an SC-VAE encoder and/or an SS encoder")
    if kind not in ("shape", "material"):
        raise ValueError(f"kind must be 'shape' or 'material', got {kind!r}")
    for what, value, given in (("latent name", name, encoder), ("SS latent name", ss_name, ss_encoder)):
        if given is not None and not (isinstance(value, str) and re.fullmatch(r"[A-Za-z0-9_]+", value)):
            raise ValueError(f"{what} must be alphanumeric/underscore (it becomes a field name), got {value!r}")
    if encoder is not None and ss_encoder is not None and ss_name == name:
        raise ValueError(f"SS latent name {ss_name!r} equals the latent name: ss_{name}.npy already holds the occupancy")
    data, output = Path(data), Path(output)
    if (output / "manifest.json").exists() or (output / "manifest.parquet").exists():
        raise FileExistsError(f"{output} already holds a manifest; choose another --output or delete it")
    factor = None
    if encoder is not None:
        factor = encoder.downsample_factor
        if resolution % factor:
            raise ValueError(f"resolution {resolution} is not divisible by the encoder's downsampling factor {factor}")
        ss_resolution = ss_resolution or resolution // factor
        encoder = encoder.to(device).eval()
    if ss_encoder is not None:
        occupancy_cells(torch.zeros(0, 3), resolution, ss_grid)  # the grid must divide the resolution
        if ss_grid % ss_encoder.downsample_factor:
            raise ValueError(f"SS grid {ss_grid} is not divisible by the SS encoder's factor {ss_encoder.downsample_factor}")
        ss_encoder = ss_encoder.to(device).eval()
    rows_by_key = {r["key"]: r for r in read_manifest(data)}
    decode = OVoxelDecoder(resolution, with_material=kind == "material", with_mesh=False)
    latent_stats = LatentStats(encoder.latent_channels) if encoder is not None else None
    ss_stats = LatentStats(ss_encoder.latent_channels) if ss_encoder is not None else None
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
                samples = [s for _, s in group]
                latents = [None] * len(group)
                if encoder is not None:
                    batch = materialize(collate_ovoxel(samples))
                    x = batch["material"] if kind == "material" else batch["shape"]
                    x = x.to(device)
                    if kind == "shape":
                        x = x.replace(encode_shape_features(x.feats[:, :3], x.feats[:, 3:6] > 0.5))
                    latent = encoder(x, sample_posterior=False).latent
                    latents = [(latent.feats[sl].float().cpu().numpy(), latent.coords[sl, 1:].cpu().numpy().astype(np.int32))
                               for sl in latent.layout]
                ss_latents = _ss_latents(ss_encoder, samples, resolution, ss_grid, device) if ss_encoder is not None else None
                for j, (raw, sample) in enumerate(group):
                    members, fields = {}, {}
                    if encoder is not None:
                        feats, coords = latents[j]
                        members[fmt.latent_field(name)] = fmt.encode_npz({"feats": feats, "coords": coords})
                        members[fmt.ss_field(name)] = fmt.encode_npy(_occupancy(sample["coords"], resolution, ss_resolution))
                        fields.update({f"num_tokens_{name}": len(feats), f"has_ss_{name}": True})
                        if split == stats_split:
                            latent_stats.update(feats)
                    if ss_encoder is not None:
                        z = ss_latents[j]
                        members[fmt.ss_field(ss_name)] = fmt.encode_npy(z)
                        fields[f"has_ss_{ss_name}"] = True
                        if split == stats_split:
                            ss_stats.update(z.reshape(z.shape[0], -1).T)
                    row = dict(rows_by_key.get(raw["__key__"], {}))
                    meta = json.loads(raw[fmt.META]) if fmt.META in raw else {}
                    meta.update(fields)
                    members[fmt.META] = fmt.encode_json(meta)
                    if copy_views:
                        for field in fmt.view_fields(raw) + ([fmt.VIEWS] if fmt.VIEWS in raw else []):
                            members[field] = raw[field]
                    for k in ("shard", "split", "sample_bytes", "key"):
                        row.pop(k, None)
                    row.update(fields)
                    writer.write(raw["__key__"], members, row)
                    counts[split] = counts.get(split, 0) + 1
                bar.update(len(group))
        # the writer commits its last shard on close: read the manifest rows from the shard indexes after it
        records += [r for path in writer.committed for r in json.loads(path.with_name(path.name[:-4] + ".index.json").read_text())["samples"]]
        bar.close()
        skipped += stats.samples + stats.shard_errors
    if not records:
        raise ValueError(f"no samples were encoded from {data} (splits {list(splits)})")
    write_manifest(output, records)
    summary = {"samples": counts, "skipped": skipped}
    if encoder is not None:
        stats_path = output / f"latent_{name}_stats.json"
        payload = {"name": name, "kind": kind, "resolution": resolution, "latent_resolution": resolution // factor,
                   "ss_resolution": ss_resolution, "split": stats_split}
        if stats_split in counts:
            payload.update(latent_stats.result())
        stats_path.write_text(json.dumps(payload, indent=2))
        summary["stats"] = str(stats_path)
    if ss_encoder is not None:
        ss_path = output / f"ss_{ss_name}_stats.json"
        payload = {"name": ss_name, "kind": "ss", "resolution": resolution, "grid": ss_grid,
                   "latent_resolution": ss_grid // ss_encoder.downsample_factor, "split": stats_split}
        if stats_split in counts:
            payload.update(ss_stats.result())
        ss_path.write_text(json.dumps(payload, indent=2))
        summary["ss_stats"] = str(ss_path)
    summary["seconds"] = time.perf_counter() - start
    return summary
