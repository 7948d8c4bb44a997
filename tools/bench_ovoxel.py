#!/usr/bin/env python
"""Benchmark the O-Voxel converter against the official reference figures.

First, voxel by voxel against the official converters' outputs (``design/official-outputs/``): voxel set,
flags, dual-vertex distance (default mode and ``emulate_official_precision=True``) and material p95. Then,
for every shared mesh: voxel counts at 64³ and 256³ (checked against the official converter's counts),
mesh → O-Voxel time at 256³ (min of ``--repeats`` runs) next to the official single-thread C++ time with
their ratio, and the round-trip surface distance (two-sided Hausdorff and mean, in voxels). Then 1024³ on
bunny and Duck, and O-Voxel → mesh on a ≥ 4 M-voxel sphere. Prints Markdown tables.

With ``--baseline REV [REV ...]``, the converter of each git revision (its ``trellis2/ovoxel`` package,
imported under another name) is timed side by side with the working tree's on every shared mesh at 256³:
runs alternate between the versions in one process and each takes the minimum of ``--repeats`` runs.

    python tools/bench_ovoxel.py [--shared ../shared] [--threads 2] [--repeats 5] [--out results.md]
    python tools/bench_ovoxel.py --threads 1 --repeats 15 --baseline 66fffe5 main --only-baseline
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

from trellis2.cli import run_main

# official converter on the same machine class (reference-figures.md): faces, voxels@64, voxels@256, s@256
OFFICIAL = {
    "AlphaBlendModeTest": (61, 3908, 65966, 0.069),
    "BoxTextured": (12, 23816, 390152, 0.638),
    "Duck": (4212, 15133, 242556, 0.231),
    "Silver": (576, 3519, 56833, 0.068),
    "bunny": (16301, 13852, 221510, 0.266),
    "fandisk": (5750, 10530, 167833, 0.162),
    "fuze": (1000, 5211, 84989, 0.089),
    "monkey": (968, 9782, 160792, 0.163),
    "nested": (36, 3246, 51338, 0.067),
    "pins": (3408, 8924, 147520, 0.163),
    "quadknot": (2880, 21215, 340387, 0.430),
    "soup": (100, 68646, 1319885, 3.320),
    "teapot": (894, 7134, 115587, 0.109),
    "tube": (120, 3584, 65952, 0.066),
    "wallhole": (66, 14452, 232564, 0.243),
}
OFFICIAL_1024 = {"bunny": (3.54e6, 10.9), "Duck": (3.87e6, 10.5)}
OFFICIAL_ICOSPHERE = {512: (1.24e6, 1.7), 1024: (4.94e6, 7.6)}


def _best(fn, repeats: int):
    """(min wall seconds, min CPU seconds of the process, last result). CPU time is less sensitive to a
    busy machine; wall time is the figure to compare (the official code is single-threaded)."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(walls), min(cpus), out


def import_baseline(rev: str, repo: Path, into: Path):
    """Import the ``trellis2/ovoxel`` package of git revision ``rev`` of ``repo`` as a top-level package
    extracted under ``into`` (its modules import each other relatively, so it runs on its own)."""
    try:
        sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", f"{rev}^{{commit}}"], check=True,
                             capture_output=True, text=True).stdout.strip()
        tar = subprocess.run(["git", "-C", str(repo), "archive", sha, "trellis2/ovoxel"], check=True,
                             capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        detail = detail.decode(errors="replace") if isinstance(detail, bytes) else detail
        raise SystemExit(f"--baseline {rev}: cannot read trellis2/ovoxel from git in {repo}: {detail.strip() or exc}")
    name = f"ovoxel_baseline_{sha}"
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        if hasattr(tarfile, "data_filter"):   # Python >= 3.10.12 / 3.11.4
            tf.extractall(into / "extract", filter="data")
        else:
            tf.extractall(into / "extract")
    package = into / name
    (into / "extract" / "trellis2" / "ovoxel").rename(package)
    spec = importlib.util.spec_from_file_location(name, package / "__init__.py", submodule_search_locations=[str(package)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # before it runs: its relative imports resolve through sys.modules
    spec.loader.exec_module(module)
    return module, sha


def baseline_table(emit, files, load_asset, ours, bases: dict, repeats: int, res: int = 256) -> None:
    """Working tree against baseline revisions (``{short sha: module}``) on every shared mesh at ``res``³:
    the versions run in turn within each repeat (alternating), min of ``repeats`` CPU and wall seconds."""
    head = "".join(f" {sha} CPU s | speed-up vs {sha} |" for sha in bases)
    emit(f"| mesh @{res} | voxels | ours CPU s |{head} ours wall s |" + "".join(f" {sha} wall s |" for sha in bases))
    emit("|---|---|---|" + "---|---|" * len(bases) + "---|" * (1 + len(bases)))
    fns = {"ours": ours, **{sha: mod.mesh_to_ovoxel for sha, mod in bases.items()}}
    for name in OFFICIAL:
        if name not in files:
            continue
        asset = load_asset(files[name], z_up=False)
        wall = {k: float("inf") for k in fns}
        cpu = dict(wall)
        counts = {}
        for _ in range(repeats):
            for key, fn in fns.items():
                t0, c0 = time.perf_counter(), time.process_time()
                ov = fn(asset.vertices, asset.faces, res)
                wall[key] = min(wall[key], time.perf_counter() - t0)
                cpu[key] = min(cpu[key], time.process_time() - c0)
                counts[key] = ov.num_voxels
        for key, count in counts.items():
            if count != counts["ours"]:
                raise SystemExit(f"{name}: {counts['ours']} voxels against {count} at {key}")
        cells = "".join(f" {cpu[sha]:.4f} | {cpu[sha] / cpu['ours']:.2f}x |" for sha in bases)
        walls = "".join(f" {wall[sha]:.4f} |" for sha in bases)
        emit(f"| {name} | {counts['ours']} | {cpu['ours']:.4f} |{cells} {wall['ours']:.4f} |{walls}")
    emit()


def _keys(coords, res):
    c = coords.astype("int64")
    return (c[:, 0] * res + c[:, 1]) * res + c[:, 2]


def official_output_tables(official_dir, files, emit, np, mesh_to_ovoxel, load_asset, attr_layout,
                           voxelize_material) -> None:
    """Per-mesh comparison with the official converters' per-voxel outputs."""
    emit("| mesh @R | voxels | set | flags | dv default p50 / p99 / max (vox) | dv emulated p50 / p99 / max (vox) |")
    emit("|---|---|---|---|---|---|")
    for path in sorted(official_dir.glob("*.npz")):
        if path.stem.endswith("_material"):
            continue
        ref = np.load(path)
        for res in (64, 256):
            ref_keys = _keys(ref[f"coords_{res}"], res)
            ro = np.argsort(ref_keys)
            cells, same_set, same_flags = [], True, True
            for emulate in (False, True):
                ov = mesh_to_ovoxel(ref["vertices"], ref["faces"], res, emulate_official_precision=emulate)
                keys = _keys(ov.coords.numpy(), res)
                o = np.argsort(keys)
                same_set &= keys.shape == ref_keys.shape and bool(np.array_equal(keys[o], ref_keys[ro]))
                if not same_set:
                    cells.append("n/a")
                    continue
                same_flags &= bool(np.array_equal(ov.flags.numpy()[o], ref[f"flags_{res}"][ro]))
                d = np.linalg.norm(ov.dual_vertices.numpy()[o] - ref[f"dual_local_{res}"][ro], axis=1)
                cells.append(f"{np.median(d):.5f} / {np.quantile(d, 0.99):.5f} / {d.max():.4f}")
            emit(f"| {path.stem} @{res} | {ref_keys.size} | {'identical' if same_set else 'DIFFERENT'} | "
                 f"{'identical' if same_flags else 'DIFFERENT'} | {cells[0]} | {cells[1]} |")
    emit()
    emit("| material @R | common voxels (official) | " + " | ".join(f"{a} p95" for a, _ in attr_layout) + " |")
    emit("|---|---|" + "---|" * len(attr_layout))
    for path in sorted(official_dir.glob("*_material.npz")):
        name = path.stem[: -len("_material")]
        if name not in files:
            continue
        ref = np.load(path)
        asset = load_asset(files[name], z_up=False)
        for res in (64, 256):
            ov = mesh_to_ovoxel(asset.vertices, asset.faces, res)
            attrs = voxelize_material(asset, ov)
            ref_keys = _keys(ref[f"coords_{res}"], res)
            _, ours, theirs = np.intersect1d(_keys(ov.coords.numpy(), res), ref_keys, return_indices=True)
            cells = []
            for attr, _ in attr_layout:
                diff = np.abs(attrs[attr].numpy()[ours].astype(int) - ref[f"{attr}_{res}"][theirs].astype(int))
                cells.append(" / ".join(f"{x:g}" for x in np.quantile(diff, 0.95, axis=0)))
            emit(f"| {name} @{res} | {ours.size} ({ref_keys.size}) | " + " | ".join(cells) + " |")
    emit()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--distance-samples", type=int, default=100_000)
    p.add_argument("--skip-1024", action="store_true")
    p.add_argument("--skip-official-outputs", action="store_true")
    p.add_argument("--baseline", metavar="REV", nargs="+",
                   help="also time the converters of these git revisions side by side with the working tree's")
    p.add_argument("--only-baseline", action="store_true", help="with --baseline: print only that comparison")
    p.add_argument("--out", help="also write the tables to this Markdown file")
    args = p.parse_args(argv)
    if args.only_baseline and not args.baseline:
        p.error("--only-baseline needs --baseline REV")

    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import numba
    import numpy as np
    import torch
    import trimesh

    numba.set_num_threads(args.threads)
    torch.set_num_threads(args.threads)
    from trellis2.ovoxel import mesh_to_ovoxel, ovoxel_to_mesh  # after the thread settings, as numba and torch
    from trellis2.sparse.cpu import cpu_model
    from trellis2.ovoxel.asset import load_asset
    from trellis2.ovoxel.distance import hausdorff_distance
    from trellis2.ovoxel.material import ATTR_LAYOUT, voxelize_material

    mesh_dir = Path(args.shared) / "assets" / "meshes"
    files = {f.stem: f for f in sorted(mesh_dir.iterdir()) if f.suffix.lower() in (".glb", ".obj", ".ply", ".stl")}
    lines = []

    def emit(s: str = "") -> None:
        print(s, flush=True)
        lines.append(s)

    emit(f"Machine: {os.cpu_count()} cores ({cpu_model()}), {args.threads} threads (Numba + torch), "
         f"min of {args.repeats} runs.")
    emit()
    # warm-up: load the cached Numba kernels
    a0 = load_asset(files["tube"])
    mesh_to_ovoxel(a0.vertices, a0.faces, 32)
    ovoxel_to_mesh(mesh_to_ovoxel(a0.vertices, a0.faces, 32))

    if args.baseline:
        with tempfile.TemporaryDirectory(prefix="bench-ovoxel-") as tmp:
            bases = {}
            for i, rev in enumerate(args.baseline):
                base, sha = import_baseline(rev, Path(__file__).resolve().parents[1], Path(tmp) / str(i))
                base.mesh_to_ovoxel(a0.vertices, a0.faces, 32)   # compiles the baseline's kernels
                bases[sha] = base
            baseline_table(emit, files, load_asset, mesh_to_ovoxel, bases, args.repeats)
        if args.only_baseline:
            if args.out:
                Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
            return

    official_dir = Path(args.shared) / "design" / "official-outputs"
    if official_dir.is_dir() and not args.skip_official_outputs:
        official_output_tables(official_dir, files, emit, np, mesh_to_ovoxel, load_asset, ATTR_LAYOUT,
                               voxelize_material)

    emit("| mesh | faces | voxels @64 (official) | voxels @256 (official) | match | ours s @256 | ours CPU s "
         "| official s @256 | speed-up | RT HD / mean @64 (vox) | RT HD / mean @256 (vox) | dv vs official-precision "
         "emulation mean / p99 (vox) |")
    emit("|---|---|---|---|---|---|---|---|---|---|---|---|")
    all_match = True
    for name, (faces_ref, n64_ref, n256_ref, t_ref) in OFFICIAL.items():
        if name not in files:
            emit(f"| {name} | missing | | | | | | | | | | |")
            continue
        asset = load_asset(files[name], z_up=False)   # file axes, as the official reference counts
        ov64 = mesh_to_ovoxel(asset.vertices, asset.faces, 64)
        t256, c256, ov256 = _best(lambda: mesh_to_ovoxel(asset.vertices, asset.faces, 256), args.repeats)
        match = ov64.num_voxels == n64_ref and ov256.num_voxels == n256_ref
        all_match &= match
        dists = []
        for ov in (ov64, ov256):
            v, f = ovoxel_to_mesh(ov)
            d = hausdorff_distance(asset.vertices, asset.faces, v.numpy(), f.numpy(), samples=args.distance_samples)
            dists.append(f"{d.hausdorff * ov.resolution:.3f} / {d.mean * ov.resolution:.4f}")
        emu = mesh_to_ovoxel(asset.vertices, asset.faces, 256, emulate_official_precision=True)
        dd = (emu.dual_vertices - ov256.dual_vertices).norm(dim=1)
        emu_txt = f"{float(dd.mean()):.5f} / {float(dd.quantile(0.99)):.4f}"
        emit(f"| {name} | {asset.num_faces} | {ov64.num_voxels} ({n64_ref}) | {ov256.num_voxels} ({n256_ref}) | "
             f"{'yes' if match else 'NO'} | {t256:.3f} | {c256:.3f} | {t_ref:.3f} | {t_ref / t256:.2f}x | {dists[0]} | "
             f"{dists[1]} | {emu_txt} |")
    emit()
    emit(f"Voxel counts identical to the official converter on all meshes: {'yes' if all_match else 'NO'}")
    emit()

    if not args.skip_1024:
        emit("| mesh @1024 | voxels (official) | ours s | ours CPU s | official s | speed-up |")
        emit("|---|---|---|---|---|---|")
        for name, (nref, tref) in OFFICIAL_1024.items():
            asset = load_asset(files[name], z_up=False)
            t, c, ov = _best(lambda: mesh_to_ovoxel(asset.vertices, asset.faces, 1024), max(1, args.repeats // 2))
            emit(f"| {name} | {ov.num_voxels} ({nref / 1e6:.2f} M) | {t:.2f} | {c:.2f} | {tref:.1f} | "
                 f"{tref / t:.2f}x |")
        emit()

    sphere = trimesh.creation.icosphere(subdivisions=5)
    sv = np.asarray(sphere.vertices) * 0.5 * 0.99999
    sf = np.asarray(sphere.faces)
    emit("| icosphere (81920 faces) | voxels | mesh → O-Voxel s (CPU s) | official s | O-Voxel → mesh s (CPU s) "
         "| faces |")
    emit("|---|---|---|---|---|---|")
    for res in ((512, 1024) if not args.skip_1024 else (512,)):
        t_enc, c_enc, ov = _best(lambda: mesh_to_ovoxel(sv, sf, res), max(1, args.repeats // 2))
        t_dec, c_dec, (v, f) = _best(lambda: ovoxel_to_mesh(ov), max(1, args.repeats // 2))
        emit(f"| R={res} | {ov.num_voxels} | {t_enc:.2f} ({c_enc:.2f}) | {OFFICIAL_ICOSPHERE[res][1]:.1f} | "
             f"{t_dec:.2f} ({c_dec:.2f}) | {f.shape[0]} |")
    emit()
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    run_main(main)
