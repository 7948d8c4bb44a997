"""Structured-latent datasets for the shape and material flows: joining latent folders, synthetic data.

Latent folders come from :func:`trellis2.data.encode.encode_dataset` (``tools/encode_latents.py``):
``latent_<name>.npz`` (``feats`` (L, C) float32 on ``coords`` (L, 3) = ``unique(coords // 16)``), the prompt
views, and ``latent_<name>_stats.json`` beside them (per-channel mean and standard deviation over the
training split, the normalisation of the flows).

* :func:`join_latents` merges the latents of several such folders (same source, same keys) into one, e.g.
  ``shape_512`` and ``material_512`` for the material flow, which reads both per sample (its coords must
  be equal). The statistics files are copied.
* :func:`make_synthetic_latents` makes a small latent dataset from procedural assets and randomly
  initialised SC-VAE encoders (smoke runs and ``debug=fast``).

The ``latent`` data module (:class:`LatentDataModule`, below) reads the result.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

import torch

from ..models.loading import build
from ..registry import DATAMODULES
from . import format as fmt
from .datamodules import LatentDecoder, ShardDataModule, _num_tokens, collate_latent
from .encode import encode_dataset
from .filters import SampleFilter
from .prepare import PrepareConfig, finished, prepare_whole
from .synthetic import write_synthetic_assets
from .shards import ShardWriter, list_shards, read_manifest, write_manifest
from .stream import SkipStats, iter_shard_samples

__all__ = ["join_latents", "make_synthetic_latents", "stats_path"]

log = logging.getLogger(__name__)


def stats_path(folder: str | Path, name: str) -> Path:
    """The statistics file of latent ``name`` in a latent dataset folder."""
    return Path(folder) / f"latent_{name}_stats.json"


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
    output = Path(output)
    unknown = sorted(set(kinds) - {"shape", "material"})
    if not kinds or unknown:
        raise ValueError(f"make_synthetic_latents: kinds must be shape and/or material, got {list(kinds)}")
    assets = output.parent / (output.name + "_assets")
    ovoxels = output.parent / (output.name + "_ovoxel")
    if not finished(ovoxels):  # absent, or an interrupted preparation (continued here)
        write_synthetic_assets(assets, int(num), int(seed), asset_kinds)
        prepare_whole(PrepareConfig(inputs=[str(assets)], output=str(ovoxels), resolutions=[int(resolution)],
                                    num_views=int(num_views), view_size=int(view_size),
                                    val_fraction=float(val_fraction), workers=int(workers), progress=progress))
    folders = []
    for i, kind in enumerate(kinds):
        folder = output if len(kinds) == 1 else output.parent / f"{output.name}_{kind}"
        if not (folder / "manifest.json").is_file():
            torch.manual_seed(int(seed) + i)
            encoder = build("scvae_encoder", encoder_preset)
            encode_dataset(encoder, ovoxels, folder, f"{kind}_{resolution}", int(resolution), kind=kind,
                           progress=progress)
        folders.append(folder)
    if len(folders) > 1:
        return join_latents(folders[0], folders[1:], output, progress=progress)
    return {"samples": {}, "missing": 0}


@DATAMODULES.register("latent")
class LatentDataModule(ShardDataModule):
    """Latent shards for the flow models: sparse latents (``latent``), dense structure latents / grids
    (``ss``), prompt features (``cond``) or prompt images (``image_size``); ``concat_latent`` names a second
    sparse latent of each sample (``shape_latent``, on the same voxels: the material flow's shape). ``max_voxels``
    is the token budget of one micro-batch (each sample costs its latent token count, or 1 without sparse
    latents). ``synthetic`` (``{num, seed, resolution, kinds, num_views, view_size, ...}``, see
    :func:`trellis2.data.latents.make_synthetic_latents`) makes the dataset on first use."""

    collate = staticmethod(collate_latent)
    sample_size = staticmethod(_num_tokens)

    def __init__(self, path: Optional[str] = None, datasets: Optional[Sequence[Any]] = None, *,
                 latent: Optional[str] = None, ss: Optional[str] = None, cond: Optional[str] = None,
                 image_size: Optional[int] = None, min_score: Optional[float] = None,
                 max_tokens_per_sample: Optional[int] = None, concat_latent: Optional[str] = None, **kwargs):
        super().__init__(path, datasets, **kwargs)
        if not (latent or ss):
            raise ValueError("LatentDataModule needs latent=<name> and/or ss=<name>")
        if concat_latent and not latent:
            raise ValueError("LatentDataModule: concat_latent needs latent=<name>")
        self.latent, self.ss, self.cond, self.image_size = latent, ss, cond, image_size
        self.concat_latent = concat_latent
        self.max_tokens_per_sample = max_tokens_per_sample
        required = tuple(k for k in ((f"num_tokens_{latent}" if latent else None),
                                     (f"has_ss_{ss}" if ss else None),
                                     (f"has_cond_{cond}" if cond else None),
                                     (f"num_tokens_{concat_latent}" if concat_latent else None)) if k)
        self._filter = SampleFilter(min_score=min_score, extra_keys=required)

    def sample_filter(self):
        base = self._filter
        limit, key = self.max_tokens_per_sample, f"num_tokens_{self.latent}"

        if limit is None or not self.latent:
            return base
        return _TokenLimit(base, key, int(limit))

    def row_size(self, row: Mapping) -> int:
        return int(row[f"num_tokens_{self.latent}"]) if self.latent else 1

    def make_decoder(self, train: bool) -> LatentDecoder:
        return LatentDecoder(self.latent, self.ss, self.cond, self.image_size, random_view=train, seed=self.seed,
                             concat_latent=self.concat_latent)

    def prepare_data(self) -> None:
        """With ``synthetic`` set, make the latent dataset when its folder has no manifest yet."""
        if not self.synthetic:
            return
        if len(self.specs) != 1:
            raise ValueError("synthetic latent generation needs exactly one dataset path")
        out = Path(self.specs[0].path)
        if (out / "manifest.parquet").is_file() or (out / "manifest.json").is_file():
            return
        make_synthetic_latents(out, **self.synthetic)


class _TokenLimit:
    def __init__(self, base: SampleFilter, key: str, limit: int):
        self.base, self.key, self.limit = base, key, limit

    def __call__(self, row: Mapping) -> bool:
        return self.base(row) and int(row.get(self.key) or 0) <= self.limit
