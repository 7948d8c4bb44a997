"""Pre-computed conditioning features: run an image conditioner over every prompt view of a dataset once,
so that training need not run the ViT each step (CPU training, or a GPU budget spent on the flow only).

:func:`encode_view_features` reads a prepared dataset (O-Voxel or latent shards), crops every view as in
training (:func:`trellis2.render.crop.crop_view` at the conditioner's ``image_size``), and writes a copy of
each sample with one more member, ``cond_{name}.npy`` — the (V, N, C) tokens of its V views (float16 by
default) — into ``{output}/{split}-NNNNNN.tar`` with a manifest whose rows carry ``has_cond_{name}``.
``LatentDataModule(cond=name)`` then picks one view's features per sample (uniformly at random in training)
instead of an image. The tool is ``tools/encode_views.py``.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch

from trellis2.models.conditioners import ImageConditioner

from . import format as fmt
from .shards import ShardWriter, list_shards, read_manifest, write_manifest
from .stream import SkipStats, iter_shard_samples
from .views import crop_view

__all__ = ["view_tokens", "encode_view_features"]


@torch.no_grad()
def view_tokens(conditioner: ImageConditioner, raw: dict, batch_size: int = 8, threshold: float = 0.0) -> torch.Tensor:
    """(V, N, C) float32 conditioner tokens of every view of one raw shard sample (training crop)."""
    views = fmt.view_fields(raw)
    if not views:
        raise KeyError(f"sample {raw.get('__key__')} has no prompt views")
    device = conditioner.mean.device
    out = []
    for start in range(0, len(views), batch_size):
        images = torch.stack([crop_view(fmt.decode_image(raw[v]), conditioner.image_size, threshold)
                              for v in views[start:start + batch_size]])
        out.append(conditioner(images.to(device)).float().cpu())
    return torch.cat(out)


def encode_view_features(conditioner: ImageConditioner, data: Union[str, Path], output: Union[str, Path], name: str, *,
                         splits: tuple[str, ...] = ("train", "val"), dtype: str = "float16", batch_size: int = 8,
                         progress: bool = True) -> dict:
    """Copy the dataset ``data`` to ``output`` with ``cond_{name}.npy`` added to every sample; returns a
    summary ``{samples: {split: n}, skipped, views, tokens, channels, seconds}``. Samples without views or
    whose views cannot be read are skipped (counted)."""
    from tqdm import tqdm

    if not re.fullmatch(r"[A-Za-z0-9_]+", name):
        raise ValueError(f"feature name must be alphanumeric/underscore (it becomes a field name), got {name!r}")
    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype must be float16 or float32, got {dtype!r}")
    data, output = Path(data), Path(output)
    if data.resolve() == output.resolve():
        raise ValueError(f"output must differ from the input dataset {data} (shards are copied, not edited)")
    if (output / "manifest.json").exists() or (output / "manifest.parquet").exists():
        raise FileExistsError(f"{output} already holds a manifest; choose another output or delete it")
    rows_by_key = {r["key"]: r for r in read_manifest(data)}
    conditioner.eval()
    records, counts, skipped, shapes = [], {}, 0, set()
    start = time.perf_counter()
    for split in splits:
        shards = [str(p) for p in list_shards(data, split)]
        if not shards:
            continue
        stats = SkipStats()
        total = sum(1 for r in rows_by_key.values() if r.get("split") == split)
        bar = tqdm(total=total, desc=f"{name} features {split}", unit="sample", disable=not progress)
        with ShardWriter(output, split) as writer:
            for raw in iter_shard_samples(shards, stats):
                bar.update(1)
                try:
                    tokens = view_tokens(conditioner, raw, batch_size)
                except Exception as exc:  # noqa: BLE001 - an unreadable sample is counted and skipped
                    stats.note("sample", f"{type(exc).__name__}: {str(exc)[:200]}")
                    continue
                shapes.add(tuple(tokens.shape))
                members = {k: v for k, v in raw.items() if not k.startswith("__")}
                members[fmt.cond_field(name)] = fmt.encode_npy(tokens.numpy().astype(dtype))
                meta = json.loads(raw[fmt.META]) if fmt.META in raw else {}
                meta[f"has_cond_{name}"] = True
                members[fmt.META] = fmt.encode_json(meta)
                row = {k: v for k, v in rows_by_key.get(raw["__key__"], {}).items()
                       if k not in ("shard", "split", "sample_bytes", "key")}
                row[f"has_cond_{name}"] = True
                writer.write(raw["__key__"], members, row)
                counts[split] = counts.get(split, 0) + 1
        bar.close()
        records += [r for path in writer.committed
                    for r in json.loads(path.with_name(path.name[:-4] + ".index.json").read_text())["samples"]]
        skipped += stats.samples + stats.shard_errors
    if not records:
        raise ValueError(f"no samples with views were encoded from {data} (splits {list(splits)})")
    write_manifest(output, records)
    views = sorted({s[0] for s in shapes})
    return {"samples": counts, "skipped": skipped, "views": views, "tokens": shapes.pop()[1],
            "channels": conditioner.channels, "seconds": time.perf_counter() - start}
