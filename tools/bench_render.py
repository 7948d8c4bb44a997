"""Benchmark the mesh renderer against Embree ray casting (open3d RaycastingScene, embreex) on the same view.

For each mesh size it renders mask + depth + normal of one 512² view (eval camera: radius 10, FoV 6°, the
object fills the frame) and casts the same pixel-centre rays with Embree. Reported: min-of-N wall time,
ratios to open3d's ray casting, the number of covered pixels (a correctness cross-check) and the
backward pass of a loss over the antialiased maps.

    python tools/bench_render.py --threads 2 --faces 100000 1000000
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from trellis2.cli import run_main

REPO = Path(__file__).resolve().parents[1]
# torch and the renderer are imported inside the functions that use them, which run after the arguments are
# read: --help answers without loading them


def bench_mesh(n_faces: int, shared: Path | None) -> tuple[np.ndarray, np.ndarray, str]:
    """A mesh of about ``n_faces`` triangles: the shared bunny refined and simplified, else a bumpy sphere."""
    import fast_simplification
    import trimesh

    src = None if shared is None else shared / "assets" / "meshes" / "bunny.ply"
    if src is not None and src.is_file():
        mesh = trimesh.load(src, force="mesh")
        name = "bunny"
    else:
        mesh = trimesh.creation.icosphere(subdivisions=5)
        d = mesh.vertices
        mesh = trimesh.Trimesh(d * (1 + 0.1 * np.sin(7 * d[:, :1]) * np.cos(5 * d[:, 1:2])), mesh.faces)
        name = "bumpy sphere"
    v = mesh.vertices
    v = (v - (v.min(0) + v.max(0)) / 2) * (0.99999 / (v.max(0) - v.min(0)).max())
    mesh = trimesh.Trimesh(v, mesh.faces, process=False)
    while len(mesh.faces) < n_faces:
        mesh = mesh.subdivide()
    vs, fs = mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32)
    if len(fs) > n_faces:
        vs, fs = fast_simplification.simplify(vs, fs, target_reduction=1.0 - n_faces / len(fs))
    return vs.astype(np.float32), fs.astype(np.int64), name


def min_time(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def min_cpu_time(fn, repeats: int) -> float:
    """Min-of-N process CPU seconds (all threads): robust to other processes sharing the machine."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def memory_probe(mesh_file: str, resolution: int, threads: int) -> None:
    """Child process: peak RSS growth (MiB) over one mask+depth+normal render, sampled every 2 ms."""
    import threading

    import psutil
    import torch

    from trellis2.render import eval_cameras, render_mesh

    torch.set_num_threads(threads)

    data = np.load(mesh_file)
    v, f = torch.from_numpy(data["v"]), torch.from_numpy(data["f"])
    cam = eval_cameras(resolution)[0]
    proc = psutil.Process()
    base = proc.memory_info().rss
    peak = [base]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            time.sleep(0.002)

    t = threading.Thread(target=sample)
    t.start()
    render_mesh(v, f, cam)
    done.set()
    t.join()
    print(f"{(peak[0] - base) / 2**20:.0f}")


def measure_memory(vs, fs, resolution: int, threads: int) -> float | None:
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "mesh.npz")
        np.savez(path, v=vs, f=fs)
        res = subprocess.run([sys.executable, __file__, "--memory-probe", path, "--resolution", str(resolution),
                              "--threads", str(threads)], capture_output=True, text=True)
        try:
            return float(res.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return None


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--faces", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--memory-probe", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_probe:
        memory_probe(args.memory_probe, args.resolution, args.threads)
        return

    import torch

    from trellis2.render import eval_cameras, rasterize, render_mesh

    torch.set_num_threads(args.threads)

    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001 - open3d needs system libraries that may be missing
        o3d = None
        print(f"open3d unavailable ({exc}); its column is skipped")
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except Exception as exc:  # noqa: BLE001
        rtcore_scene = None
        print(f"embreex unavailable ({exc}); its column is skipped")

    shared = args.shared if args.shared.is_dir() else None
    device = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize()) if device.type == "cuda" else (lambda: None)
    cam = eval_cameras(args.resolution)[0]
    origins, dirs = cam.pixel_rays(normalize=True)
    rays = torch.cat([origins, dirs], -1).reshape(-1, 6).numpy().astype(np.float32)
    print(f"# {args.resolution}² view, torch threads {torch.get_num_threads()}, open3d nthreads {args.threads}, "
          f"device {device}, min of {args.repeats}")
    rows = []
    for n in args.faces:
        vs, fs, name = bench_mesh(n, shared)
        vt = torch.from_numpy(vs).to(device)
        ft = torch.from_numpy(fs).to(device)
        c = cam.to(device)
        row = {"mesh": f"{name} {len(fs):,} faces"}

        def vis():
            rasterize(vt, ft, c)
            sync()

        def maps(aa):
            def run():
                render_mesh(vt, ft, c, antialias=aa)
                sync()
            return run

        vis()
        row["raster"] = min_time(vis, args.repeats)
        row["maps"] = min_time(maps(False), args.repeats)
        row["maps+aa"] = min_time(maps(True), args.repeats)
        row["maps cpu"] = min_cpu_time(maps(False), args.repeats)
        if device.type == "cpu":
            row["peak MiB"] = measure_memory(vs, fs, args.resolution, args.threads)
        out = render_mesh(vt, ft, c, antialias=False)
        row["pixels"] = int((out["mask"] > 0).sum())

        vg = vt.clone().requires_grad_(True)

        def fwd_bwd():
            o = render_mesh(vg, ft, c, antialias=True)
            loss = o["mask"].mean() + o["depth"].mean() + o["normal"].abs().mean()
            loss.backward()
            sync()

        fwd_bwd()
        row["fwd+bwd"] = min_time(fwd_bwd, args.repeats)

        if o3d is not None:
            scene = o3d.t.geometry.RaycastingScene(nthreads=args.threads)
            t0 = time.perf_counter()
            scene.add_triangles(o3d.core.Tensor(vs), o3d.core.Tensor(fs.astype(np.uint32)))
            r = o3d.core.Tensor(rays)
            res = scene.cast_rays(r, nthreads=args.threads)  # first cast builds the BVH
            row["o3d build+cast"] = time.perf_counter() - t0
            row["o3d cast"] = min_time(lambda: scene.cast_rays(r, nthreads=args.threads), args.repeats)
            row["o3d cast cpu"] = min_cpu_time(lambda: scene.cast_rays(r, nthreads=args.threads), args.repeats)
            row["o3d pixels"] = int(np.isfinite(res["t_hit"].numpy()).sum())
        if rtcore_scene is not None:
            o32, d32 = np.ascontiguousarray(rays[:, :3]), np.ascontiguousarray(rays[:, 3:])

            def embree_run():
                sc = rtcore_scene.EmbreeScene()
                TriangleMesh(sc, vs, fs.astype(np.int32))
                return sc

            t0 = time.perf_counter()
            sc = embree_run()
            sc.run(o32, d32, output=1)
            row["embreex build+cast"] = time.perf_counter() - t0
            row["embreex cast"] = min_time(lambda: sc.run(o32, d32, output=1), args.repeats)
        rows.append(row)

    cols = ["raster", "maps", "maps+aa", "fwd+bwd", "o3d cast", "o3d build+cast", "embreex cast", "embreex build+cast",
            "maps cpu", "o3d cast cpu"]
    print("wall seconds unless marked cpu (process CPU seconds, all threads); ratios: maps / o3d cast (wall, cpu)")
    print("| mesh | " + " | ".join(cols) + " | ratio wall | ratio cpu | peak MiB | pixels (ours / o3d) |")
    print("|" + "---|" * (len(cols) + 5))
    for row in rows:
        vals = [f"{row[c]:.3f}" if c in row else "—" for c in cols]
        ratio = f"{row['maps'] / row['o3d cast']:.2f}×" if "o3d cast" in row else "—"
        ratio_c = f"{row['maps cpu'] / row['o3d cast cpu']:.2f}×" if "o3d cast cpu" in row and row["o3d cast cpu"] > 0 else "—"
        mem = f"{row['peak MiB']:.0f}" if row.get("peak MiB") is not None else "—"
        px = f"{row['pixels']:,} / {row['o3d pixels']:,}" if "o3d pixels" in row else f"{row['pixels']:,}"
        print(f"| {row['mesh']} | " + " | ".join(vals) + f" | {ratio} | {ratio_c} | {mem} | {px} |")


if __name__ == "__main__":
    run_main(main)
