#!/usr/bin/env python
"""Shape-reconstruction evaluation with the paper's Table 1 columns.

    python tools/eval_recon.py --meshes DIR|SHARDS --resolution 256 [--ckpt CKPT] [--out DIR]

Without ``--ckpt`` it measures the O-Voxel representation itself: every asset (normalised to the unit
cube the official way) is converted mesh → O-Voxel at ``--resolution`` → mesh and the result is compared
with the asset. ``#tokens`` is then the number of active voxels and "decode time" the O-Voxel → mesh
time. With ``--ckpt`` (a trellis2 shape-VAE checkpoint, EMA weights when present) the O-Voxel is encoded
and decoded by the SC-VAE (its inference ``reconstruct``: predicted structure and flags); ``#tokens`` is
then the number of latent tokens and "decode time" the encode + decode + mesh extraction time.

``--meshes`` is a folder of mesh files (glb/gltf/obj/ply/stl/off) or trellis2 data shards (a ``.tar``,
a folder of ``.tar`` files, or a glob); from shards the normalised ``mesh.npz`` member is used.

Writes ``per_asset.csv`` and ``table.md`` (per-asset rows and the mean) under ``--out`` and prints the
table. An asset that cannot be read or scored does not stop the run: it gets a row with its ``error``
in the CSV and a line under "Failed" in the table, the mean covers the scored assets, and the exit
status is 1 (0 when every asset was scored). Metrics (:mod:`trellis2.metrics.evaluate`, which runs the
evaluation): MD ×1e6 and F1 @ 1e-8 on full surfaces (1 M + 1 M points, point-to-mesh), CD ×1e6 and F1 @ 1e-6
on outer surfaces (100 depth views, 1 M + 1 M points), normal-map PSNR / LPIPS over the 4 evaluation views.
"""

from __future__ import annotations

import argparse
import csv
import glob
import math
import sys
import time
from pathlib import Path

from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES
from trellis2.cli import run_main

# numpy, torch and the metrics are imported inside the functions that use them, which run after the
# arguments are read: --help answers without loading them

COLUMNS = [
    ("asset", "asset", "{}"),
    ("faces", "faces", "{:d}"),
    ("tokens", "#tokens", "{:d}"),
    ("encode_s", "encode s", "{:.3f}"),
    ("decode_s", "decode s", "{:.3f}"),
    ("md", "MD ×1e6 ↓", "{:.4f}"),
    ("md_f1", "F1@1e-8 ↑", "{:.4f}"),
    ("cd", "CD ×1e6 ↓", "{:.4f}"),
    ("cd_f1", "F1@1e-6 ↑", "{:.4f}"),
    ("normal_psnr", "PSNR-N ↑", "{:.2f}"),
    ("normal_lpips", "LPIPS-N ↓", "{:.4f}"),
]
MATERIAL_COLUMNS = [
    ("asset", "asset", "{}"),
    ("base_color_psnr", "base colour PSNR ↑", "{:.2f}"),
    ("base_color_lpips", "base colour LPIPS ↓", "{:.4f}"),
    ("mra_psnr", "MRA PSNR ↑", "{:.2f}"),
    ("mra_lpips", "MRA LPIPS ↓", "{:.4f}"),
    ("shaded_psnr", "shaded PSNR ↑", "{:.2f}"),
    ("shaded_lpips", "shaded LPIPS ↓", "{:.4f}"),
]


# --- inputs ----------------------------------------------------------------------------------------
def _shard_paths(spec: str) -> list[str] | None:
    """The shard files ``spec`` names, or None when it is not a shard spec."""
    p = Path(spec)
    if any(ch in spec for ch in "*?["):
        found = sorted(glob.glob(spec))
        return found if found and all(f.endswith(".tar") for f in found) else None
    if p.is_file() and p.suffix == ".tar":
        return [str(p)]
    if p.is_dir():
        tars = sorted(str(x) for x in p.rglob("*.tar"))
        has_meshes = any(x.suffix.lower() in SUPPORTED_SUFFIXES for x in p.iterdir())
        return tars if tars and not has_meshes else None
    return None


def iter_references(spec: str, limit: int | None):
    """Yield a :class:`~trellis2.metrics.evaluate.ReferenceMesh` per asset of ``spec`` (normalised to the unit
    cube; with its textured ``asset`` for mesh files); one that cannot be read carries the exception."""
    import numpy as np

    from trellis2.metrics.evaluate import ReferenceMesh

    shards = _shard_paths(spec)
    count = 0
    if shards is not None:
        import webdataset as wds

        from trellis2.data.format import decode_mesh

        for sample in wds.WebDataset(shards, shardshuffle=False, empty_check=False):
            if "mesh.npz" not in sample:
                continue
            try:
                mesh = decode_mesh(sample["mesh.npz"])
            except Exception as exc:  # noqa: BLE001 - one broken sample is one failed row
                yield ReferenceMesh(sample["__key__"], None, None, error=exc)
            else:
                yield ReferenceMesh(sample["__key__"], np.asarray(mesh["vertices"], np.float64),
                                    np.asarray(mesh["faces"], np.int64))
            count += 1
            if limit and count >= limit:
                return
        return
    folder = Path(spec)
    if not folder.is_dir():
        raise SystemExit(f"--meshes: {spec} is neither a folder of meshes nor data shards")
    from trellis2.data.checks import inspect_asset_file
    from trellis2.ovoxel.asset import load_asset

    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in SUPPORTED_SUFFIXES)
    if not files:
        raise SystemExit(f"--meshes: no mesh files ({', '.join(SUPPORTED_SUFFIXES)}) in {folder}")
    for f in files[:limit] if limit else files:
        try:
            for warning in inspect_asset_file(f):  # the checks of convert.py and prepare (a truncated GLB, ...)
                print(f"  warning: {f.name}: {warning}")
            asset = load_asset(f)
        except Exception as exc:  # noqa: BLE001 - one unreadable file is one failed row
            yield ReferenceMesh(f.stem, None, None, error=exc)
            continue
        yield ReferenceMesh(f.stem, np.asarray(asset.vertices, np.float64), np.asarray(asset.faces, np.int64),
                            asset=asset)


# --- the SC-VAE's reconstruction ---------------------------------------------------------------------
def load_system(ckpt: str):
    """The LightningModule a trellis2 checkpoint was written by (its EMA weights when present), in eval."""
    import torch

    from trellis2.registry import SYSTEMS

    path = Path(ckpt)
    if not path.is_file():
        raise SystemExit(f"--ckpt: no checkpoint at {ckpt}")
    meta = torch.load(path, map_location="cpu", weights_only=False).get("trellis2", {})
    name = meta.get("system")
    classes = {SYSTEMS.get(n).__name__: SYSTEMS.get(n) for n in SYSTEMS.names()}
    if name not in classes:
        raise SystemExit(f"--ckpt: {ckpt} names system {name!r}, not one of {sorted(classes)} (not a trellis2 checkpoint?)")
    system = classes[name].load_from_checkpoint(str(path), map_location="cpu")
    if hasattr(system, "load_initial_weights"):
        system.load_initial_weights(str(path), use_ema=True)  # EMA weights when the checkpoint has them
    if not hasattr(system, "reconstruct") or not hasattr(system, "encoder"):
        raise SystemExit(f"--ckpt: system {name} has no encoder/reconstruct; a shape VAE is needed")
    return system.eval()


def vae_reconstruction(system, resolution: int):
    """Mesh → O-Voxel → SC-VAE encode/decode (the system's inference ``reconstruct``) → mesh, as a
    ``reconstruct`` callable of :func:`~trellis2.metrics.evaluate.evaluate_reconstructions`."""
    import numpy as np
    import torch

    from trellis2.data.datamodules import collate_ovoxel, materialize, shape_sample
    from trellis2.metrics.evaluate import Reconstruction
    from trellis2.models.scvae.features import encode_shape_features
    from trellis2.ovoxel import mesh_to_ovoxel
    from trellis2.ovoxel.storage import quantize_dual_vertices

    def reconstruct(ref) -> Reconstruction:
        ov = mesh_to_ovoxel(ref.vertices.astype(np.float32), ref.faces, resolution)
        # the samples the data module makes from shards, so the VAE sees what it was trained on
        batch = materialize(collate_ovoxel([shape_sample(ref.name, ov, quantize_dual_vertices)]))
        with torch.no_grad():
            x = batch["shape"]
            enc = system.encoder(x.replace(encode_shape_features(x.feats[:, :3], x.feats[:, 3:] > 0.5)),
                                 sample_posterior=False)
            tokens = int(enc.latent.feats.shape[0])
            t0 = time.perf_counter()
            recs = system.reconstruct(batch, 1)
            t1 = time.perf_counter()
        if not recs:
            return Reconstruction(np.zeros((0, 3)), np.zeros((0, 3), np.int64), tokens, float("nan"), t1 - t0)
        rec = recs[0]
        return Reconstruction(rec["vertices"].detach().cpu().numpy().astype(np.float64),
                              rec["faces"].detach().cpu().numpy(), tokens, float("nan"), t1 - t0)

    return reconstruct


# --- output ----------------------------------------------------------------------------------------
def _fmt(key: str, value) -> str:
    fmt = dict((k, f) for k, _, f in COLUMNS + MATERIAL_COLUMNS)[key]
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return fmt.format(value)


def markdown_table(rows: list[dict], columns) -> str:
    lines = ["| " + " | ".join(h for _, h, _ in columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(k, r.get(k)) for k, _, _ in columns) + " |")
    return "\n".join(lines)


def mean_row(rows: list[dict], columns=COLUMNS) -> dict:
    out: dict = {"asset": f"**mean ({len(rows)})**"}
    for key, _, fmt in columns[1:]:
        vals = [r[key] for r in rows if r.get(key) is not None and not (isinstance(r[key], float) and math.isnan(r[key]))]
        if vals:
            m = sum(vals) / len(vals)
            out[key] = int(round(m)) if "d" in fmt else m
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", required=True, help="folder of meshes, or data shards (.tar / folder / glob)")
    parser.add_argument("--resolution", type=int, required=True, help="O-Voxel resolution")
    parser.add_argument("--ckpt", default=None, help="SC-VAE checkpoint (default: measure the O-Voxel itself)")
    parser.add_argument("--out", default=None, help="output folder (default: eval_recon_R<resolution>)")
    parser.add_argument("--md-points", type=int, default=1_000_000)
    parser.add_argument("--cd-points", type=int, default=1_000_000)
    parser.add_argument("--cd-views", type=int, default=100)
    parser.add_argument("--cd-view-resolution", type=int, default=256, help="pixels per side of each depth view (per round)")
    parser.add_argument("--image-size", type=int, default=512, help="normal-map resolution")
    parser.add_argument("--lpips", choices=("auto", "pretrained", "random", "off"), default="auto",
                        help="auto: pretrained VGG if its weights are on disk, else off")
    parser.add_argument("--lpips-weights", default=None, help="torchvision vgg16 weights file or folder")
    parser.add_argument("--normal-backend", default="raycast", help="raycast (CPU) or a trellis2.render rasterizer")
    parser.add_argument("--materials", action="store_true",
                        help="also compare voxel materials with the textured asset (mesh files, no --ckpt)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N assets")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: torch's own, which follows OMP_NUM_THREADS)")
    args = parser.parse_args(argv)

    import torch

    from trellis2.metrics.evaluate import EvalSettings, evaluate_reconstructions
    from trellis2.metrics.render_metrics import load_lpips_distance

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    lpips_fn, lpips_note = None, "off"
    if args.lpips in ("auto", "pretrained", "random"):
        try:
            lpips_fn = load_lpips_distance(pretrained=args.lpips != "random", backbone_path=args.lpips_weights)
            lpips_note = "VGG, random trunk (not comparable)" if args.lpips == "random" else "VGG"
        except FileNotFoundError as exc:
            if args.lpips == "pretrained":
                raise SystemExit(str(exc))
            lpips_note = "n/a: VGG16 weights not on disk"
            print(f"LPIPS disabled: {exc}", file=sys.stderr)
    system = load_system(args.ckpt) if args.ckpt else None
    if system is not None and getattr(system, "resolution", args.resolution) != args.resolution:
        raise SystemExit(f"--resolution {args.resolution} does not match the checkpoint's {system.resolution}")
    references = list(iter_references(args.meshes, args.limit))
    # created once the inputs are known to be good: a failed call leaves no empty folder behind
    out_dir = Path(args.out or f"eval_recon_R{args.resolution}")
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = EvalSettings(md_points=args.md_points, cd_points=args.cd_points, cd_views=args.cd_views,
                            cd_view_resolution=args.cd_view_resolution, image_size=args.image_size,
                            normal_backend=args.normal_backend, materials=args.materials, seed=args.seed)
    result = evaluate_reconstructions(references, args.resolution, settings, lpips_fn=lpips_fn,
                                      reconstruct=None if system is None else vae_reconstruction(system, args.resolution))
    rows, failed = result.rows, result.failed

    fields = [k for k, _, _ in COLUMNS] + ["md_precision", "md_recall", "cd_precision", "cd_recall", "eval_s", "error"]
    if args.materials:
        fields += [k for k, _, _ in MATERIAL_COLUMNS[1:]]
    with open(out_dir / "per_asset.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows + failed)
    source = f"SC-VAE reconstruction ({Path(args.ckpt).name})" if args.ckpt else "mesh → O-Voxel → mesh"
    failed_note = f" ({len(failed)} failed)" if failed else ""
    header = (f"{source} at {args.resolution}³, {len(rows)} assets{failed_note} from `{Path(args.meshes).name}`; "
              f"MD {args.md_points:,} + {args.md_points:,} points, CD {args.cd_views} views / "
              f"{args.cd_points:,} points, normal maps 4 views at {args.image_size}², LPIPS: {lpips_note}; "
              f"{result.seconds:.0f} s total with {torch.get_num_threads()} threads.")
    table = markdown_table(rows + [mean_row(rows)], COLUMNS)
    mat_rows = [r for r in rows if "base_color_psnr" in r]
    if mat_rows:
        table += ("\n\nMaterials (voxel attributes on the reconstructed mesh vs the textured asset, same 4 views):\n\n"
                  + markdown_table(mat_rows + [mean_row(mat_rows, MATERIAL_COLUMNS)], MATERIAL_COLUMNS))
    if failed:
        table += f"\n\nFailed ({len(failed)}), not in the mean:\n\n" + "\n".join(
            f"- {f['asset']}: {f['error']}" for f in failed)
    (out_dir / "table.md").write_text(header + "\n\n" + table + "\n")
    print(header)
    print()
    print(table)
    print(f"\nwrote {out_dir / 'per_asset.csv'} and {out_dir / 'table.md'}")
    return 1 if failed else 0


if __name__ == "__main__":
    run_main(main)
