"""Benchmark 3×3×3 submanifold convolution on CPU: trellis2 backends side by side with spconv and dense conv3d.

Workloads: spherical shells (radius 0.4·R, |r − 0.4·R| < t voxels), surface voxels of the bundled
meshes (when ``../shared/assets/meshes`` exists), a solid block and a random-occupancy grid.
Columns: neighbour-map build (ms, kept separate), min-of-N forward and forward+backward (ms),
effective GFLOP/s (2·pairs·Ci·Co / t, active pairs only), the ratio to spconv fp32 forward at 1
thread, saved-for-backward memory. spconv (``pip install spconv``, CPU build) runs at 1 thread, since
its 2-thread CPU path races; the run also reports that race. The header names the CPU and its measured
matmul rate per dtype and engine (``torch.mm``; oneDNN for fp32, :mod:`trellis2.sparse.cpu`); every row
shows the rate of the GEMM it runs on ("mm GFLOP/s": its dtype, thread count and engine), so a bf16 row
on a CPU without bf16 hardware reads as such. The torch backend's fp32 GEMM engine is oneDNN by default
(``TorchBackend(gemm="auto")``); the ``torch-masked (torch.mm)`` row is the same algorithm on ``torch.mm``,
side by side. Half types whose matmul is more than 8× slower than fp32 here are skipped unless
``--dtypes`` names them.

Examples::

    python tools/bench_sparse_conv.py                       # acceptance workload + main table
    python tools/bench_sparse_conv.py --suite quick         # seconds: smoke test
    python tools/bench_sparse_conv.py --suite full --repeats 5
    python tools/bench_sparse_conv.py --suite neighbor      # map-build timings up to 1 M voxels at 1024³
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np

from trellis2.cli import run_main

if TYPE_CHECKING:  # annotations only
    import torch

    from trellis2.sparse.backends.torch_backend import TorchBackend

REPO_ROOT = Path(__file__).resolve().parents[1]
# torch and the sparse backends are imported inside the functions that use them, which run after the
# arguments are read: --help answers without loading them

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    tqdm = None


# --- workloads ----------------------------------------------------------------------------------------


def shell_coords(res: int, radius_frac: float = 0.4, half_thickness: float = 1.0) -> torch.Tensor:
    """Voxels whose centre (i + 0.5) lies within ``half_thickness`` of a sphere of radius ``radius_frac·res``
    centred in a ``res³`` grid, sorted, batch 0. Built column by column (no res³ array)."""
    import torch

    r = radius_frac * res
    c = (np.arange(res) + 0.5 - res / 2).astype(np.float64)
    dxy2 = c[:, None] ** 2 + c[None, :] ** 2  # (res, res)
    lo2 = (r - half_thickness) ** 2 - dxy2
    hi2 = (r + half_thickness) ** 2 - dxy2
    out = []
    for ix in range(res):
        ys = np.nonzero(hi2[ix] > 0)[0]
        if ys.size == 0:
            continue
        # |z| in (sqrt(max(lo2, 0)), sqrt(hi2)) with z = k + 0.5 − res/2
        zlo = np.sqrt(np.maximum(lo2[ix, ys], 0.0))
        zhi = np.sqrt(hi2[ix, ys])
        for sign in (-1.0, 1.0):
            # candidate k range for this sign, then exact test
            kmin = np.floor(res / 2 - 0.5 + (sign * zlo if sign > 0 else -zhi)).astype(np.int64) - 1
            kmax = np.ceil(res / 2 - 0.5 + (sign * zhi if sign > 0 else -zlo)).astype(np.int64) + 1
            span = int((kmax - kmin).max()) + 1 if ys.size else 0
            ks = kmin[:, None] + np.arange(span)[None, :]
            valid = (ks >= 0) & (ks < res) & (ks <= kmax[:, None])
            z = ks + 0.5 - res / 2
            d = np.sqrt(dxy2[ix, ys][:, None] + z * z)
            keep = valid & (np.abs(d - r) < half_thickness) & ((z > 0) if sign > 0 else (z <= 0))
            yy, kk = np.nonzero(keep)
            out.append(np.stack([np.full(yy.size, ix), ys[yy], ks[yy, kk]], axis=1))
    xyz = np.concatenate(out) if out else np.zeros((0, 3), np.int64)
    xyz = np.unique(xyz, axis=0)
    coords = np.concatenate([np.zeros((xyz.shape[0], 1), np.int64), xyz], axis=1)
    return torch.from_numpy(coords.astype(np.int32))


def mesh_surface_coords(path: Path, res: int, samples_per_voxel: float = 8.0) -> Optional[torch.Tensor]:
    """Voxels of a ``res³`` grid over [-0.5, 0.5]³ touched by dense surface samples of a mesh (trimesh)."""
    import torch

    try:
        import trimesh
    except ImportError:
        return None
    mesh = trimesh.load(path, force="mesh")
    if mesh.is_empty or len(mesh.faces) == 0:
        return None
    lo, hi = mesh.bounds
    scale = 0.99999 / float((hi - lo).max())
    verts = (mesh.vertices - (lo + hi) / 2) * scale
    mesh = trimesh.Trimesh(verts, mesh.faces, process=False)
    n = int(mesh.area * res * res * samples_per_voxel) + 1000
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    ijk = np.clip(np.floor((pts + 0.5) * res), 0, res - 1).astype(np.int64)
    ijk = np.unique(ijk, axis=0)
    coords = np.concatenate([np.zeros((ijk.shape[0], 1), np.int64), ijk], axis=1)
    return torch.from_numpy(coords.astype(np.int32))


def solid_coords(side: int) -> torch.Tensor:
    import torch

    r = torch.arange(side)
    xyz = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    return torch.cat([torch.zeros(xyz.shape[0], 1, dtype=torch.long), xyz], 1).to(torch.int32)


def random_occupancy_coords(side: int, frac: float, seed: int = 0) -> torch.Tensor:
    import torch

    g = torch.Generator().manual_seed(seed)
    lin = torch.nonzero(torch.rand(side**3, generator=g) < frac).squeeze(1)
    xyz = torch.stack([lin // (side * side), (lin // side) % side, lin % side], 1)
    return torch.cat([torch.zeros(xyz.shape[0], 1, dtype=torch.long), xyz], 1).to(torch.int32)


@dataclass
class Workload:
    name: str
    coords: Callable[[], torch.Tensor]
    channels: list  # (Ci, Co) pairs


def suite(name: str, shared: Optional[Path]) -> list[Workload]:
    acceptance = Workload("shell R=256 (263,240)", lambda: shell_coords(256), [(64, 64)])
    if name == "quick":
        return [Workload("shell R=32", lambda: shell_coords(32), [(32, 32), (64, 64)])]
    if name == "acceptance":
        return [acceptance]
    out = [
        acceptance,
        Workload("shell R=64", lambda: shell_coords(64), [(64, 64), (128, 128), (256, 256)]),
        Workload("shell R=128", lambda: shell_coords(128), [(32, 32), (64, 64), (128, 128)]),
        Workload("shell R=256", lambda: shell_coords(256), [(32, 32)]),
    ]
    if name == "full":
        out += [
            Workload("shell R=16 (SC-VAE C2S)", lambda: shell_coords(16), [(1024, 4096)]),
            Workload("shell R=32 (SC-VAE C2S)", lambda: shell_coords(32), [(512, 2048)]),
            Workload("shell R=64 (SC-VAE C2S)", lambda: shell_coords(64), [(256, 1024)]),
            Workload("shell R=128 (SC-VAE C2S)", lambda: shell_coords(128), [(128, 512)]),
            Workload("shell R=256 (SC-VAE S2C)", lambda: shell_coords(256), [(64, 16)]),
            Workload("solid 32³", lambda: solid_coords(32), [(64, 64)]),
            Workload("10% of 64³", lambda: random_occupancy_coords(64, 0.1), [(64, 64)]),
            Workload("shell R=512 (~1 M)", lambda: shell_coords(512), [(32, 32)]),
        ]
    if shared is not None:
        for mesh_name, res in (("bunny.obj", 256), ("Duck.glb", 256)):
            for cand in sorted((shared / "assets" / "meshes").glob(mesh_name.split(".")[0] + ".*")):
                out.append(
                    Workload(f"{cand.stem} surface @{res}", lambda p=cand, r=res: mesh_surface_coords(p, r), [(64, 64)])
                )
                break
    return out


# --- timing helpers --------------------------------------------------------------------------------------


_LAST_CPU = [math.nan]


def min_time(fn: Callable[[], object], repeats: int) -> float:
    """Min-of-N wall seconds; the min-of-N process CPU seconds is left in ``_LAST_CPU[0]`` (at 1 thread
    it approximates the wall time of an unshared core, which a busy machine does not give)."""
    best = math.inf
    best_cpu = math.inf
    for _ in range(repeats):
        gc.collect()
        c = time.process_time()
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    _LAST_CPU[0] = best_cpu
    return best


@contextlib.contextmanager
def threads(n: int):
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def saved_bytes(fn: Callable[[], torch.Tensor]) -> int:
    """Bytes of tensors saved for backward by ``fn``'s autograd graph (weights counted too)."""
    import torch

    seen: dict[int, int] = {}

    def pack(t: torch.Tensor):
        seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    del out
    return sum(seen.values())


# --- runners ---------------------------------------------------------------------------------------------


class SpconvRunner:
    """spconv 2.x CPU SubMConv3d (Native algorithm) with its CPU-backward patch."""

    def __init__(self):
        import spconv.pytorch as spc
        import spconv.pytorch.ops as spops

        spops.get_current_stream = lambda: 0  # spconv's backward calls torch.cuda.current_stream() otherwise
        self.spc = spc

    def make(self, coords: torch.Tensor, weight: torch.Tensor):
        import torch

        spc = self.spc
        co, ci = weight.shape[0], weight.shape[-1]
        conv = spc.SubMConv3d(ci, co, 3, bias=False, indice_key="bench", algo=spc.ConvAlgo.Native)
        with torch.no_grad():
            conv.weight.copy_(weight)  # spconv's KRSC layout equals ours
        shape = (coords[:, 1:].max(0).values + 1).tolist()
        return conv, shape

    def tensor(self, feats, coords, shape):
        return self.spc.SparseConvTensor(feats, coords, shape, 1)


def run_workload(wl: Workload, args, spconv: Optional[SpconvRunner], rows: list, peaks: dict, progress) -> None:
    import torch
    import torch.nn.functional as F

    from trellis2.sparse import build_neighbor_map
    from trellis2.sparse.backends.torch_backend import Gemm, masked_plan, min_block_rows_for

    coords = wl.coords()
    if coords is None:
        return
    n = coords.shape[0]
    with threads(args.threads):
        build_neighbor_map(coords)  # warm the JIT
        t_map = min_time(lambda: build_neighbor_map(coords), args.repeats)
        nmap = build_neighbor_map(coords)
    pairs = nmap.num_pairs
    for ci, co in wl.channels:
        if args.max_gflop and 2 * pairs * ci * co / 1e9 > args.max_gflop:
            continue
        g = torch.Generator().manual_seed(0)
        x32 = torch.randn(n, ci, generator=g)
        w32 = torch.randn(co, 3, 3, 3, ci, generator=g) / math.sqrt(27 * ci)
        flops = 2 * pairs * ci * co
        with threads(args.threads):
            t_plan = min_time(lambda: masked_plan(build_neighbor_map(coords), 0.1, min_block_rows_for(co)), 1) - t_map
        base: dict = {}
        reference = None

        def record(impl, dtype, nthreads, fwd, fwdbwd, mem, err, fwd_cpu=math.nan, engine="mm"):
            peak = peaks.get((dtype, nthreads, engine), float("nan"))
            rows.append(
                dict(
                    workload=wl.name,
                    n=n,
                    pairs_per_voxel=pairs / max(1, n),
                    ci=ci,
                    co=co,
                    impl=impl,
                    dtype=str(dtype).replace("torch.", ""),
                    threads=nthreads,
                    map_ms=t_map * 1e3,
                    plan_ms=t_plan * 1e3,
                    fwd_ms=fwd * 1e3,
                    fwd_cpu_ms=fwd_cpu * 1e3,
                    fwdbwd_ms=None if fwdbwd is None else fwdbwd * 1e3,
                    gflops=flops / fwd / 1e9,
                    mm_gflops=peak,
                    pct_peak=100 * flops / fwd / 1e9 / peak,
                    saved_mib=None if mem is None else mem / 2**20,
                    err=err,
                )
            )

        # spconv fp32 at 1 thread: the baseline
        if spconv is not None and not args.no_spconv:
            conv, shape = spconv.make(coords, w32)
            with threads(1):
                st = spconv.tensor(x32, coords, shape)
                out_sp = conv(st).features  # builds and caches the pairs on st
                fwd = min_time(lambda: conv(st).features, args.repeats)
                fwd_cpu = _LAST_CPU[0]

                def fb():
                    xr = x32.clone().requires_grad_()
                    o = conv(spconv.tensor(xr, coords, shape)).features
                    o.backward(torch.ones_like(o))

                fb()
                fwdbwd = None if args.no_backward else min_time(fb, args.repeats)
                mem = saved_bytes(lambda: conv(spconv.tensor(x32.clone().requires_grad_(), coords, shape)).features)
            reference = out_sp.detach()
            base["spconv"] = fwd
            base["spconv_cpu"] = fwd_cpu
            record("spconv", torch.float32, 1, fwd, fwdbwd, mem, 0.0, fwd_cpu)
            if args.spconv_race:
                with threads(2):
                    a = conv(spconv.tensor(x32, coords, shape)).features
                    b = conv(spconv.tensor(x32, coords, shape)).features
                rows[-1]["race"] = float((a - b).abs().max().detach())
                rows[-1]["race_vs_1thread"] = max(float((a - out_sp).abs().max().detach()), float((b - out_sp).abs().max().detach()))
        progress()

        for dtype in args.dtypes:
            x = x32.to(dtype)
            w = w32.to(dtype)
            for label, be in backends_to_time(args, dtype):
                for nthreads in args.thread_list:
                    with threads(nthreads):
                        out = be.submanifold_conv3d(x, w, None, nmap)  # builds the plan
                        fwd = min_time(lambda: be.submanifold_conv3d(x, w, None, nmap), args.repeats)
                        fwd_cpu = _LAST_CPU[0]

                        def fb():
                            xr = x.clone().requires_grad_()
                            wr = w.clone().requires_grad_()
                            o = be.submanifold_conv3d(xr, wr, None, nmap)
                            o.backward(torch.ones_like(o))

                        fwdbwd = None
                        if not args.no_backward:
                            fb()
                            fwdbwd = min_time(fb, args.repeats)
                        mem = saved_bytes(
                            lambda: be.submanifold_conv3d(x.clone().requires_grad_(), w.clone().requires_grad_(), None, nmap)
                        )
                    if reference is None:
                        reference = out.float()
                    err = float((out.float() - reference).norm() / reference.norm().clamp(min=1e-30))
                    record(label, dtype, nthreads, fwd, fwdbwd, mem, err, fwd_cpu, Gemm(be.gemm, dtype, x.device).engine)
                    progress()

        # dense conv3d (oneDNN) roofline for small grids
        ext = (coords[:, 1:].max(0).values + 1).tolist()
        if math.prod(ext) * max(ci, co) * 4 <= args.dense_limit_mb * 2**20:
            for nthreads in args.thread_list:
                with threads(nthreads):
                    dense = torch.zeros(1, ci, *ext)
                    c = coords.long()
                    dense[0, :, c[:, 1], c[:, 2], c[:, 3]] = x32.t()
                    wd = w32.permute(0, 4, 1, 2, 3).contiguous()
                    F.conv3d(dense, wd, padding=1)
                    fwd = min_time(lambda: F.conv3d(dense, wd, padding=1), args.repeats)
                record("dense conv3d", torch.float32, nthreads, fwd, None, None, float("nan"))
        for r in rows:
            if r["workload"] == wl.name and r["ci"] == ci and r["co"] == co and "spconv" in base:
                r["vs_spconv"] = base["spconv"] / r["fwd_ms"] * 1e3
                if r["threads"] == 1 and base.get("spconv_cpu"):
                    r["cpu_vs_spconv"] = base["spconv_cpu"] / r["fwd_cpu_ms"] * 1e3


def backends_to_time(args, dtype: torch.dtype) -> list[tuple[str, TorchBackend]]:
    """The (label, backend) rows of one dtype: masked, masked on ``torch.mm`` where its default engine
    is another (fp32 with oneDNN), offset (fp32 unless ``--all``), auto (with ``--auto``)."""
    import torch

    from trellis2.sparse.backends.torch_backend import Gemm, TorchBackend

    impls = [("torch-masked", TorchBackend("masked"))]
    if Gemm("auto", dtype, torch.device("cpu")).engine != "mm":
        impls.append(("torch-masked (torch.mm)", TorchBackend("masked", gemm="mm")))
    if dtype == torch.float32 or args.all:
        impls.append(("torch-offset", TorchBackend("offset")))
    if args.auto:
        impls.append(("torch-auto", TorchBackend("auto")))
    return impls


def print_table(rows: list) -> None:
    cols = [
        ("workload", "{}"),
        ("n", "{:,}"),
        ("pairs_per_voxel", "{:.1f}"),
        ("ci", "{}"),
        ("co", "{}"),
        ("impl", "{}"),
        ("dtype", "{}"),
        ("threads", "{}"),
        ("map_ms", "{:.0f}"),
        ("plan_ms", "{:.0f}"),
        ("fwd_ms", "{:.1f}"),
        ("fwd_cpu_ms", "{:.1f}"),
        ("fwdbwd_ms", "{:.1f}"),
        ("gflops", "{:.1f}"),
        ("mm_gflops", "{:.1f}"),
        ("pct_peak", "{:.0f}"),
        ("vs_spconv", "{:.2f}x"),
        ("cpu_vs_spconv", "{:.2f}x"),
        ("saved_mib", "{:.1f}"),
        ("err", "{:.1e}"),
    ]
    header = ["workload", "N", "pairs/vox", "Ci", "Co", "impl", "dtype", "thr", "map ms", "plan ms", "fwd ms",
              "fwd CPU ms", "fwd+bwd ms", "GFLOP/s", "mm GFLOP/s", "% mm peak", "fwd vs spconv", "CPU-time vs spconv (1 thr)",
              "saved MiB", "rel err"]
    table = [header]
    for r in rows:
        line = []
        for key, fmt in cols:
            v = r.get(key)
            line.append("—" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v))
        table.append(line)
    print("| " + " | ".join(table[0]) + " |")
    print("|" + "|".join("---" for _ in table[0]) + "|")
    for line in table[1:]:
        print("| " + " | ".join(line) + " |")
    for r in rows:
        if r["impl"].startswith("torch-masked") and r["threads"] == 1 and r["dtype"] == "float32" and "vs_spconv" in r:
            print(f"# {r['workload']} C={r['ci']}→{r['co']}, fp32, 1 thread: {r['impl']} {r['fwd_ms']:.0f} ms, "
                  f"spconv {r['fwd_ms'] * r['vs_spconv']:.0f} ms: {r['vs_spconv']:.2f}× "
                  f"(CPU time {r.get('cpu_vs_spconv', float('nan')):.2f}×)")
    races = [r for r in rows if "race" in r]
    for r in races:
        print(
            f"spconv at 2 threads, {r['workload']} C={r['ci']}→{r['co']}: two runs differ by up to {r['race']:.3g}, "
            f"vs 1 thread by up to {r['race_vs_1thread']:.3g}"
        )


def neighbor_suite(args) -> None:
    import torch

    from trellis2.sparse import build_neighbor_map
    from trellis2.sparse.backends.torch_backend import masked_plan

    cases = [
        ("shell R=64", lambda: shell_coords(64)),
        ("shell R=256 (263,240)", lambda: shell_coords(256)),
        ("shell R=256, rows shuffled", lambda: shell_coords(256)[torch.randperm(263240, generator=torch.Generator().manual_seed(0))]),
        ("shell R=1024, |r−R|<0.25 (~1 M)", lambda: shell_coords(1024, 0.4, 0.25)),
        ("shell R=1024, |r−R|<0.25, rows shuffled", None),
    ]
    print("| coords | N | extent | map (merge) ms | map (searchsorted) ms | plan ms |")
    print("|---|---|---|---|---|---|")
    prev = None
    for name, make in cases:
        coords = make() if make is not None else prev[torch.randperm(prev.shape[0], generator=torch.Generator().manual_seed(0))]
        prev = coords
        with threads(args.threads):
            build_neighbor_map(coords)
            t_merge = min_time(lambda: build_neighbor_map(coords, method="merge"), args.repeats)
            t_ss = min_time(lambda: build_neighbor_map(coords, method="searchsorted"), max(1, args.repeats // 2))
            t_plan = min_time(lambda: masked_plan(build_neighbor_map(coords), 0.1, 32), args.repeats) - t_merge
        ext = "×".join(str(int(v) + 1) for v in coords[:, 1:].max(0).values.tolist())
        print(f"| {name} | {coords.shape[0]:,} | {ext} | {t_merge * 1e3:.0f} | {t_ss * 1e3:.0f} | {t_plan * 1e3:.0f} |")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", choices=["acceptance", "main", "full", "quick", "neighbor"], default="main")
    p.add_argument("--repeats", type=int, default=3, help="min-of-N timing (the machine may be shared)")
    p.add_argument("--threads", type=int, default=2, help="threads for the map build")
    p.add_argument("--thread-list", type=int, nargs="+", default=[1, 2], help="thread counts for our backends")
    p.add_argument("--dtypes", nargs="+", default=None,
                   help="default: float32 and bfloat16, the latter only where its matmul is within 8× of fp32")
    p.add_argument("--no-spconv", action="store_true")
    p.add_argument("--no-backward", action="store_true")
    p.add_argument("--spconv-race", action="store_true", help="also run spconv at 2 threads twice and report the race")
    p.add_argument("--auto", action="store_true", help="also time the torch backend's automatic choice")
    p.add_argument("--all", action="store_true", help="time the offset algorithm in every dtype too")
    p.add_argument("--max-gflop", type=float, default=0.0, help="skip cases above this many GFLOP per forward")
    p.add_argument("--dense-limit-mb", type=float, default=256.0)
    p.add_argument("--only", default=None, help="run only workloads whose name contains this text")
    args = p.parse_args(argv)
    import torch

    from trellis2.sparse.cpu import cpu_model, matmul_gflops, onednn_available

    explicit_dtypes = args.dtypes is not None
    args.dtypes = [getattr(torch, d) for d in (args.dtypes or ["float32", "bfloat16"])]
    print(f"# {cpu_model()}, {os.cpu_count()} logical CPUs, torch {torch.__version__}, min of {args.repeats} runs, "
          f"load average at start {os.getloadavg()[0]:.1f}")
    if args.suite == "neighbor":
        print(f"# neighbour-map build at {args.threads} threads")
        neighbor_suite(args)
        return
    spconv = None
    if not args.no_spconv:
        try:
            spconv = SpconvRunner()
        except ImportError:
            print("# spconv not importable: baseline column skipped (pip install spconv)")
    peaks = {}
    engines = ["mm"] + (["onednn"] if onednn_available() else [])
    for dtype in sorted({torch.float32, torch.bfloat16, *args.dtypes}, key=str):
        for t in sorted(set(args.thread_list) | {1}):
            for engine in engines if dtype == torch.float32 else ["mm"]:
                peaks[(dtype, t, engine)] = matmul_gflops(dtype, engine=engine, threads=t, min_seconds=0.05)
    print(f"# {cpu_model()}: matmul GFLOP/s (square, up to 1024³): " + ", ".join(
        f"{str(d).replace('torch.', '')}@{t}t {'torch.mm' if e == 'mm' else 'oneDNN'} {v:.1f}"
        for (d, t, e), v in sorted(peaks.items(), key=lambda kv: (str(kv[0][0]), kv[0][1], kv[0][2]))))
    if not explicit_dtypes:
        fp32 = peaks[(torch.float32, 1, "mm")]
        slow = [d for d in args.dtypes if d != torch.float32 and peaks[(d, 1, "mm")] * 8 < fp32]
        for d in slow:
            print(f"# {str(d).replace('torch.', '')} skipped: its matmul runs at {peaks[(d, 1, 'mm')]:.1f} GFLOP/s against "
                  f"{fp32:.1f} for fp32 on this CPU (pass --dtypes to time it anyway)")
        args.dtypes = [d for d in args.dtypes if d not in slow]
    shared = REPO_ROOT.parent / "shared"
    workloads = suite(args.suite, shared if shared.is_dir() else None)
    if args.only:
        workloads = [w for w in workloads if args.only in w.name]
    per_case = 1 + len(args.thread_list) * sum(len(backends_to_time(args, d)) for d in args.dtypes)
    steps = sum(len(w.channels) * per_case for w in workloads)
    bar = tqdm(total=steps, desc="bench", file=sys.stderr) if tqdm is not None else None
    rows: list = []
    for wl in workloads:
        run_workload(wl, args, spconv, rows, peaks, (lambda: bar.update(1)) if bar else (lambda: None))
    if bar:
        bar.close()
    print_table(rows)
    print(f"# load average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    run_main(main)
