"""Data pipeline throughput: ``prepare`` seconds per asset per stage, and DataModule decode + collate speed.

    python tools/bench_data.py                       # shared meshes, R=256, 4 views of 512²
    python tools/bench_data.py --meshes DIR --resolution 256 --views 4 --view-size 512 --threads 1

Part 1 runs ``prepare`` (one worker, ``--threads`` torch threads) on every mesh and prints, per asset and
on average, the seconds of each stage (check, load, convert, material, store, render). Part 2 streams the
resulting train shards through ``OVoxelDataModule`` with 0, 1 and 2 DataLoader workers, with and without
GT meshes, and prints samples/s, voxels/s and the ratio to the single-process loader. On a shared machine
the "2-process speed-up available" line says how much parallelism there was to gain.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from trellis2.data.prepare import PrepareConfig, prepare
from trellis2.data.shards import read_manifest
from trellis2.cli import run_main


def bench_prepare(meshes: Path, out: Path, resolution: int, views: int, view_size: int, threads: int) -> dict:
    from trellis2.data.synthetic import write_synthetic_assets  # here, not at the top: --help answers without loading trimesh

    # warm-up (Numba compilation, first-call allocations) on a throwaway synthetic asset: not a per-asset cost
    with tempfile.TemporaryDirectory() as warm:
        write_synthetic_assets(Path(warm) / "in", num=1, progress=False)
        prepare(PrepareConfig(inputs=[str(Path(warm) / "in")], output=str(Path(warm) / "out"),
                              resolutions=[resolution], num_views=min(views, 1), view_size=32, workers=1,
                              threads_per_worker=threads, progress=False))
    cfg = PrepareConfig(inputs=[str(meshes)], output=str(out), resolutions=[resolution], num_views=views,
                        view_size=view_size, val_fraction=0.0, workers=1, threads_per_worker=threads,
                        shard_max_samples=2, progress=False)  # several shards, so loader workers split them
    t0 = time.perf_counter()
    summary = prepare(cfg)
    wall = time.perf_counter() - t0
    rows = read_manifest(out)
    stages = [s for s in ("check", "load", "convert", "material", "store", "render")
              if any(f"time_{s}" in r for r in rows)]
    print(f"\n## prepare: R={resolution}, {views} views of {view_size}², 1 worker, {threads} thread(s)\n")
    print("| asset | faces | voxels | " + " | ".join(f"{s} s" for s in stages) + " | total s |")
    print("|---|---|---|" + "---|" * (len(stages) + 1))
    for r in sorted(rows, key=lambda r: Path(r["source"]).name):
        t = [r.get(f"time_{s}") or 0.0 for s in stages]
        print(f"| {Path(r['source']).name} | {r['num_faces']} | {r[f'num_voxels_{resolution}']} | "
              + " | ".join(f"{x:.3f}" for x in t) + f" | {sum(t):.3f} |")
    n = max(len(rows), 1)
    means = [sum((r.get(f"time_{s}") or 0.0) for r in rows) / n for s in stages]
    print(f"| **mean of {len(rows)}** | | | " + " | ".join(f"**{m:.3f}**" for m in means)
          + f" | **{sum(means):.3f}** |")
    print(f"\nwall {wall:.1f} s for {summary['processed']} assets ({summary['failed']} failed"
          + (f": {summary['failures_by_stage']}" if summary["failed"] else "") + ")")
    return summary


def _measure(dm, seconds: float) -> tuple[int, int, int, float]:
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)  # start-up (worker start, first shard open) is not throughput
    n_batches = n_samples = n_voxels = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        b = next(it)
        n_batches += 1
        n_samples += len(b["keys"])
        n_voxels += int(b["num_voxels"].sum())
    dt = time.perf_counter() - t0
    del it
    return n_batches, n_samples, n_voxels, dt


def bench_loader(data: Path, resolution: int, workers_list, seconds: float, max_voxels: int, repeats: int) -> None:
    import torch  # here, not at the top (as the data module, Lightning): --help answers without loading them

    from trellis2.data.datamodules import OVoxelDataModule

    print(f"\n## decode + collate: R={resolution} O-Voxels, voxel budget {max_voxels}, "
          f"torch threads per process {torch.get_num_threads()}, best of {repeats} x {seconds:g} s\n")
    print("| workers | GT mesh | batches | samples/s | voxels/s (M) | ratio |")
    print("|---|---|---|---|---|---|")
    configs = [(with_mesh, workers) for with_mesh in (False, True) for workers in workers_list]
    best: dict = {}
    for _ in range(repeats):  # configurations interleaved, so a burst of load elsewhere hits all of them
        for with_mesh, workers in configs:
            dm = OVoxelDataModule(path=str(data), resolution=resolution, with_mesh=with_mesh, max_voxels=max_voxels,
                                  num_workers=workers, val_split=None, batches_per_epoch=100_000, shuffle_buffer=4)
            dm.setup("fit")
            m = _measure(dm, seconds)
            if (with_mesh, workers) not in best or m[1] / m[3] > best[(with_mesh, workers)][1] / best[(with_mesh, workers)][3]:
                best[(with_mesh, workers)] = m
    for with_mesh, workers in configs:
        n_batches, n_samples, n_voxels, dt = best[(with_mesh, workers)]
        base = best[(with_mesh, workers_list[0])]
        ratio = (n_samples / dt) / (base[1] / base[3])
        print(f"| {workers} | {'yes' if with_mesh else 'no'} | {n_batches} | {n_samples / dt:.1f} | "
              f"{n_voxels / dt / 1e6:.2f} | {ratio:.2f}x |")


def _burn(n: int) -> int:
    s = 0
    for i in range(n):
        s += i * i
    return s


def available_parallelism(n: int = 5_000_000) -> float:
    """Speed-up of 2 processes over 1 on a pure-Python loop right now (a shared machine gives < 2)."""
    import multiprocessing as mp

    t0 = time.perf_counter()
    _burn(n), _burn(n)
    serial = time.perf_counter() - t0
    with mp.get_context("fork").Pool(2) as pool:
        pool.map(_burn, [1000, 1000])  # start-up
        t0 = time.perf_counter()
        pool.map(_burn, [n, n])
        parallel = time.perf_counter() - t0
    return serial / parallel


def main(argv=None) -> int:
    repo = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", type=Path, default=repo.parent / "shared" / "assets" / "meshes")
    ap.add_argument("--data", type=Path, default=None, help="use these prepared shards (skip part 1)")
    ap.add_argument("--out", type=Path, default=None, help="where part 1 writes its shards (default: temp)")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--view-size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=1, help="torch threads in each process")
    ap.add_argument("--workers", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--seconds", type=float, default=10.0, help="measuring time per loader configuration")
    ap.add_argument("--max-voxels", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=2, help="measurements per loader configuration (best kept)")
    args = ap.parse_args(argv)

    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch  # after the arguments (and OMP_NUM_THREADS): --help answers without loading torch

    torch.set_num_threads(args.threads)
    print(f"machine: {os.cpu_count()} CPUs; torch {torch.__version__}; {args.threads} torch thread(s) per process; "
          f"2-process speed-up available now: {available_parallelism():.2f}x")
    tmp = None
    data = args.data
    if data is None:
        if args.out is None:
            tmp = tempfile.TemporaryDirectory(prefix="bench_data_")
            out = Path(tmp.name)
        else:
            out = args.out
        bench_prepare(args.meshes, out, args.resolution, args.views, args.view_size, args.threads)
        data = out
    bench_loader(data, args.resolution, args.workers, args.seconds, args.max_voxels, args.repeats)
    print(f"\n2-process speed-up available at the end: {available_parallelism():.2f}x")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    run_main(main)
