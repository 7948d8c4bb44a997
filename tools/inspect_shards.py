"""Inspect a prepared dataset folder: counts, voxel histograms, failures, a contact sheet of prompt views.

    python tools/inspect_shards.py data/shards
    python tools/inspect_shards.py data/shards --sheet sheet.png --max-views 64 --verify
"""

from __future__ import annotations

import argparse
import collections
import json
import math
from pathlib import Path

import numpy as np

from trellis2.data import format as fmt
from trellis2.data.shards import FailureLog, list_shards, read_manifest
from trellis2.cli import run_main


def histogram(values, bins: int = 10, width: int = 40) -> list[str]:
    """Text histogram with log2-spaced bins (voxel counts span orders of magnitude)."""
    v = np.asarray([x for x in values if x is not None and x > 0], dtype=np.float64)
    if v.size == 0:
        return ["  (no values)"]
    lo, hi = math.floor(math.log2(v.min())), math.ceil(math.log2(v.max()) + 1e-9)
    hi = max(hi, lo + 1)
    edges = np.unique(np.round(np.logspace(lo, hi, num=min(bins, hi - lo) + 1, base=2)).astype(np.int64))
    counts, _ = np.histogram(v, bins=edges)
    top = max(counts.max(), 1)
    return [f"  [{edges[i]:>9d}, {edges[i + 1]:>9d})  {counts[i]:>6d}  {'#' * int(round(width * counts[i] / top))}"
            for i in range(len(counts))]


def summarize(data_dir: Path) -> dict:
    rows = read_manifest(data_dir)
    splits = collections.Counter(r["split"] for r in rows)
    res_keys = sorted({k for r in rows for k in r if k.startswith("num_voxels_")}, key=lambda k: int(k.split("_")[-1]))
    maps = collections.Counter(m for r in rows for m in (r.get("pbr_maps") or []))
    failures = FailureLog(data_dir / "failures.jsonl").load()
    shards = {s: [p for p in list_shards(data_dir, s)] for s in splits}
    return {"rows": rows, "splits": splits, "res_keys": res_keys, "maps": maps, "failures": failures, "shards": shards}


def print_report(data_dir: Path, info: dict) -> None:
    rows = info["rows"]
    print(f"dataset {data_dir}: {len(rows)} samples")
    for split, n in sorted(info["splits"].items()):
        sizes = [p.stat().st_size for p in info["shards"][split]]
        print(f"  {split}: {n} samples in {len(sizes)} shards, {sum(sizes) / 2**20:.1f} MiB "
              f"(largest shard {max(sizes, default=0) / 2**20:.1f} MiB)")
    print(f"  with material: {sum(bool(r.get('has_material')) for r in rows)}; maps: {dict(info['maps'])}")
    faces = [r.get("num_faces") for r in rows if r.get("num_faces") is not None]
    if faces:
        print(f"  faces: min {min(faces)}, median {int(np.median(faces))}, max {max(faces)}")
    scored = [r["score"] for r in rows if r.get("score") is not None]
    if scored:
        print(f"  scores: {len(scored)} scored, mean {np.mean(scored):.3f}")
    for k in info["res_keys"]:
        print(f"voxels at {k.split('_')[-1]}^3:")
        print("\n".join(histogram([r.get(k) for r in rows])))
    tkeys = sorted({k for r in rows for k in r if k.startswith("time_")})
    if tkeys:
        print("mean seconds per asset: " + ", ".join(
            f"{k[5:]} {np.mean([r[k] for r in rows if r.get(k) is not None]):.3f}" for k in tkeys))
    fails = info["failures"]
    print(f"failures: {len(fails)}")
    for stage, n in collections.Counter(f.get("stage") for f in fails.values()).most_common():
        print(f"  {stage}: {n}")
    for f in list(fails.values())[:20]:
        print(f"    {Path(f.get('source', '?')).name}: [{f.get('stage')}] {f.get('error_type')}: {f.get('reason')}")


def iter_samples(data_dir: Path, splits):
    from webdataset.tariterators import tarfile_samples

    errors = []

    def handler(exc):
        errors.append(f"{type(exc).__name__}: {exc}")
        return True

    for split in splits:
        for shard in list_shards(data_dir, split):
            for s in tarfile_samples([{"url": str(shard)}], handler=handler):
                yield shard, s
    if errors:
        print(f"tar read errors: {errors}")


def asset_label(sample: dict) -> str:
    """A sample's name for people: the stem of its source file (from ``meta.json``), else its key."""
    try:
        source = json.loads(sample[fmt.META]).get("source")
    except (KeyError, ValueError):
        source = None
    return Path(source).stem if source else str(sample.get("__key__", "?"))


def label_tile(tile_img, text: str):
    """The tile with ``text`` on a dark strip along its bottom edge (clipped to the tile's width)."""
    from PIL import ImageDraw, ImageFont

    w, h = tile_img.size
    strip = max(6, min(14, h // 5))
    draw = ImageDraw.Draw(tile_img)
    draw.rectangle([0, h - strip, w, h], fill=(32, 32, 32))
    try:
        font = ImageFont.load_default(size=max(6, strip - 3))
    except TypeError:  # Pillow < 10.1: one bitmap size
        font = ImageFont.load_default()
    draw.text((2, h - strip + 1), text, fill=(255, 255, 255), font=font)
    return tile_img


def contact_sheet(data_dir: Path, splits, out: Path, max_views: int, tile: int) -> list[str]:
    """Write a grid of prompt views, each tile labelled with its asset's name; returns the labels."""
    from PIL import Image

    tiles, labels = [], []
    for _, s in iter_samples(data_dir, splits):
        label = asset_label(s)
        for name in fmt.view_fields(s):
            try:
                img = Image.fromarray(fmt.decode_image(s[name]))
            except Exception as exc:  # noqa: BLE001 - a broken view is reported, the sheet goes on
                print(f"  cannot decode {s['__key__']}.{name}: {exc}")
                continue
            bg = Image.new("RGBA", img.size, (255, 255, 255, 255))
            bg.alpha_composite(img.convert("RGBA"))
            tiles.append(label_tile(bg.convert("RGB").resize((tile, tile)), label))
            labels.append(label)
            if len(tiles) >= max_views:
                break
        if len(tiles) >= max_views:
            break
    if not tiles:
        print("no prompt views found")
        return []
    cols = min(len(tiles), max(1, int(math.ceil(math.sqrt(len(tiles))))))
    rows = int(math.ceil(len(tiles) / cols))
    sheet = Image.new("RGB", (cols * tile, rows * tile), (255, 255, 255))
    for i, t in enumerate(tiles):
        sheet.paste(t, ((i % cols) * tile, (i // cols) * tile))
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    print(f"contact sheet: {len(tiles)} views of {len(set(labels))} assets -> {out}")
    return labels


def verify(data_dir: Path, splits) -> int:
    """Decode every member of every sample; returns the number of broken samples."""
    from trellis2.ovoxel.storage import from_bytes  # here, not at the top: --help answers without loading torch

    bad = 0
    n = 0
    for shard, s in iter_samples(data_dir, splits):
        n += 1
        try:
            json.loads(s[fmt.META])
            for k, v in s.items():
                if k.startswith("__"):
                    continue
                if k.endswith(".ovx"):
                    from_bytes(v)
                elif k.endswith((".webp", ".png")):
                    fmt.decode_image(v)
                elif k == fmt.MESH:
                    fmt.decode_mesh(v)
                elif k.endswith(".json"):
                    json.loads(v)
        except Exception as exc:  # noqa: BLE001 - report every broken sample
            bad += 1
            print(f"  broken sample {s.get('__key__')} in {shard.name}: {type(exc).__name__}: {exc}")
    print(f"verified {n} samples: {bad} broken")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--splits", nargs="*", default=None)
    ap.add_argument("--sheet", type=Path, default=None, help="write a contact sheet PNG of prompt views")
    ap.add_argument("--max-views", type=int, default=64)
    ap.add_argument("--tile", type=int, default=128)
    ap.add_argument("--verify", action="store_true", help="decode every member of every sample")
    args = ap.parse_args(argv)
    info = summarize(args.data_dir)
    print_report(args.data_dir, info)
    splits = args.splits or sorted(info["splits"])
    if args.sheet:
        contact_sheet(args.data_dir, splits, args.sheet, args.max_views, args.tile)
    if args.verify:
        return 1 if verify(args.data_dir, splits) else 0
    return 0


if __name__ == "__main__":
    run_main(main)
