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
status is 1 (0 when every asset was scored). Metrics (``trellis2.metrics``): MD ×1e6 and F1 @ 1e-8 on full surfaces (1 M + 1 M points,
point-to-mesh), CD ×1e6 and F1 @ 1e-6 on outer surfaces (100 depth views, 1 M + 1 M points), normal-map
PSNR / LPIPS over the 4 evaluation views.
"""

from __future__ import annotations

import argparse
import csv
import glob
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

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
        from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES

        tars = sorted(str(x) for x in p.rglob("*.tar"))
        has_meshes = any(x.suffix.lower() in SUPPORTED_SUFFIXES for x in p.iterdir())
        return tars if tars and not has_meshes else None
    return None


def iter_assets(spec: str, limit: int | None):
    """Yield ``(name, vertices (V, 3) float64, faces (F, 3) int64, asset or None, error or None)``
    normalised to the unit cube; ``asset`` (a :class:`trellis2.ovoxel.asset.Asset`, with materials) for
    mesh files. An asset that cannot be read is yielded with ``None`` arrays and the exception."""
    shards = _shard_paths(spec)
    count = 0
    if shards is not None:
        try:
            import webdataset as wds

            from trellis2.data.format import decode_mesh
        except ImportError as exc:
            raise SystemExit(f"reading shards needs webdataset and trellis2.data.format.decode_mesh: {exc}")
        for sample in wds.WebDataset(shards, shardshuffle=False, empty_check=False):
            if "mesh.npz" not in sample:
                continue
            try:
                mesh = decode_mesh(sample["mesh.npz"])
            except Exception as exc:  # noqa: BLE001 - one broken sample is one failed row
                yield sample["__key__"], None, None, None, exc
            else:
                yield (sample["__key__"], np.asarray(mesh["vertices"], np.float64),
                       np.asarray(mesh["faces"], np.int64), None, None)
            count += 1
            if limit and count >= limit:
                return
        return
    folder = Path(spec)
    if not folder.is_dir():
        raise SystemExit(f"--meshes: {spec} is neither a folder of meshes nor data shards")
    from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES, load_asset

    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in SUPPORTED_SUFFIXES)
    if not files:
        raise SystemExit(f"--meshes: no mesh files ({', '.join(SUPPORTED_SUFFIXES)}) in {folder}")
    for f in files[:limit] if limit else files:
        try:
            asset = load_asset(f)
        except Exception as exc:  # noqa: BLE001 - one unreadable file is one failed row
            yield f.stem, None, None, None, exc
            continue
        yield f.stem, np.asarray(asset.vertices, np.float64), np.asarray(asset.faces, np.int64), asset, None


# --- reconstruction --------------------------------------------------------------------------------
def ovoxel_roundtrip(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> dict:
    from trellis2.ovoxel import mesh_to_ovoxel, ovoxel_to_mesh

    t0 = time.perf_counter()
    ov = mesh_to_ovoxel(vertices.astype(np.float32), faces, resolution)
    t1 = time.perf_counter()
    rv, rf = ovoxel_to_mesh(ov)
    t2 = time.perf_counter()
    return {"vertices": rv.detach().cpu().numpy().astype(np.float64), "faces": rf.detach().cpu().numpy(),
            "tokens": int(ov.num_voxels), "encode_s": t1 - t0, "decode_s": t2 - t1, "ovoxel": ov}


def material_row(asset, rec: dict, image_size: int, lpips_fn) -> dict:
    """PSNR (and LPIPS) of base colour, metallic-roughness-alpha and shaded images: the O-Voxel's voxel
    materials on its reconstructed mesh vs the textured asset."""
    from trellis2.metrics import psnr, textured_material_images, voxel_material_images
    from trellis2.ovoxel.material import ATTR_LAYOUT, voxelize_material
    from trellis2.render import textured_mesh_from_asset

    ov = rec["ovoxel"]
    attrs = voxelize_material(asset, ov)
    feats = torch.cat([attrs[name].reshape(ov.num_voxels, ch).float() / 255.0 for name, ch in ATTR_LAYOUT], dim=1)
    pred = voxel_material_images(rec["vertices"], rec["faces"], ov.coords, feats, ov.resolution, image_size=image_size)
    gt = textured_material_images(textured_mesh_from_asset(asset), image_size=image_size)
    row = {}
    for name in ("base_color", "mra", "shaded"):
        row[f"{name}_psnr"] = float(psnr(pred[name], gt[name]).mean())
        if lpips_fn is not None:
            row[f"{name}_lpips"] = float(lpips_fn(pred[name], gt[name]).mean())
    return row


def load_system(ckpt: str):
    """The LightningModule a trellis2 checkpoint was written by (its EMA weights when present), in eval."""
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


def vae_reconstruction(system, vertices: np.ndarray, faces: np.ndarray, resolution: int, name: str) -> dict:
    """Mesh → O-Voxel → SC-VAE encode/decode (the system's inference ``reconstruct``) → mesh."""
    from trellis2.data.datamodules import collate_ovoxel, materialize, shape_sample
    from trellis2.models.scvae.features import encode_shape_features
    from trellis2.ovoxel import mesh_to_ovoxel
    from trellis2.ovoxel.storage import quantize_dual_vertices

    ov = mesh_to_ovoxel(vertices.astype(np.float32), faces, resolution)
    # the samples the data module makes from shards, so the VAE sees what it was trained on
    batch = materialize(collate_ovoxel([shape_sample(name, ov, quantize_dual_vertices)]))
    with torch.no_grad():
        x = batch["shape"]
        enc = system.encoder(x.replace(encode_shape_features(x.feats[:, :3], x.feats[:, 3:] > 0.5)), sample_posterior=False)
        tokens = int(enc.latent.feats.shape[0])
        t0 = time.perf_counter()
        recs = system.reconstruct(batch, 1)
        t1 = time.perf_counter()
    if not recs:
        return {"vertices": np.zeros((0, 3)), "faces": np.zeros((0, 3), np.int64), "tokens": tokens,
                "encode_s": float("nan"), "decode_s": t1 - t0}
    rec = recs[0]
    return {"vertices": rec["vertices"].detach().cpu().numpy().astype(np.float64),
            "faces": rec["faces"].detach().cpu().numpy(), "tokens": tokens, "encode_s": float("nan"),
            "decode_s": t1 - t0}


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
            m = float(np.mean(vals))
            out[key] = int(round(m)) if "d" in fmt else m
    return out


def evaluate_asset(args, name: str, gv: np.ndarray, gf: np.ndarray, asset, system, cameras, lpips_fn) -> dict:
    """One asset's row: reconstruction (O-Voxel round trip or SC-VAE) and every metric."""
    from trellis2.metrics import MeshScene, as_triangle_mesh, mesh_distance, normal_images, outer_chamfer_distance, psnr

    rec = (vae_reconstruction(system, gv, gf, args.resolution, name) if system is not None
           else ovoxel_roundtrip(gv, gf, args.resolution))
    row = {"asset": name, "faces": int(len(gf)), "tokens": rec["tokens"], "encode_s": rec["encode_s"],
           "decode_s": rec["decode_s"]}
    rv, rf = rec["vertices"], rec["faces"]
    if len(rf) == 0:
        row.update(md=float("nan"), md_f1=0.0, cd=float("nan"), cd_f1=0.0, normal_psnr=float("nan"))
        return row
    # validate each mesh and build its BVH once, for all the metrics of this pair
    pm, gm = as_triangle_mesh(rv, rf, name="reconstruction"), as_triangle_mesh(gv, gf, name=name)
    scenes = {"pred_scene": MeshScene(pm), "gt_scene": MeshScene(gm)}
    md = mesh_distance(pm, None, gm, None, n_points=args.md_points, seed=args.seed, **scenes)
    cd = outer_chamfer_distance(pm, None, gm, None, n_points=args.cd_points, n_views=args.cd_views,
                                resolution=args.cd_view_resolution, seed=args.seed, **scenes)
    a = normal_images(pm, cameras=cameras, backend=args.normal_backend, scene=scenes["pred_scene"])
    b = normal_images(gm, cameras=cameras, backend=args.normal_backend, scene=scenes["gt_scene"])
    row.update(md=md.reported, md_f1=md.f1, md_precision=md.precision, md_recall=md.recall,
               cd=cd.reported, cd_f1=cd.f1, cd_precision=cd.precision, cd_recall=cd.recall,
               normal_psnr=float(psnr(a, b).mean()))
    if lpips_fn is not None:
        row["normal_lpips"] = float(lpips_fn(a, b).mean())
    if args.materials and asset is not None and "ovoxel" in rec:
        row.update(material_row(asset, rec, args.image_size, lpips_fn))
    return row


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
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)

    from tqdm import tqdm

    from trellis2.metrics.render_metrics import eval_views, load_lpips_distance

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
    cameras = eval_views(args.image_size)
    system = load_system(args.ckpt) if args.ckpt else None
    if system is not None and getattr(system, "resolution", args.resolution) != args.resolution:
        raise SystemExit(f"--resolution {args.resolution} does not match the checkpoint's {system.resolution}")
    # compile the converter's Numba kernels before anything is timed
    tet = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.3]], float) - 0.1
    ovoxel_roundtrip(tet, np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]), args.resolution)

    rows: list[dict] = []
    assets = list(iter_assets(args.meshes, args.limit))
    # created once the inputs are known to be good: a failed call leaves no empty folder behind
    out_dir = Path(args.out or f"eval_recon_R{args.resolution}")
    out_dir.mkdir(parents=True, exist_ok=True)
    bar = tqdm(assets, desc=f"eval R={args.resolution}", unit="asset")
    t_start = time.perf_counter()
    failed: list[dict] = []
    for name, gv, gf, asset, error in bar:
        bar.set_postfix_str(name)
        t_asset = time.perf_counter()
        try:
            if error is not None:
                raise error
            row = evaluate_asset(args, name, gv, gf, asset, system, cameras, lpips_fn)
        except Exception as exc:  # noqa: BLE001 - the other assets are still scored
            failed.append({"asset": name, "error": f"{type(exc).__name__}: {exc}"})
            print(f"failed {name}: {type(exc).__name__}: {exc}", file=sys.stderr)
            continue
        row["eval_s"] = time.perf_counter() - t_asset
        rows.append(row)
    total = time.perf_counter() - t_start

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
              f"{total:.0f} s total with {torch.get_num_threads()} threads.")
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
    sys.exit(main())
