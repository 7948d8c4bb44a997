"""Training-step throughput of the shape SC-VAE (stage 1 losses): voxels per second, by conv backend.

    python tools/bench_scvae.py --preset tiny --resolution 64 --threads 1 2 --precision fp32 bf16
    python tools/bench_scvae.py --preset paper --resolution 256 --device cuda --precision fp32 bf16 --backends torch triton
    python tools/bench_scvae.py --preset small --resolution 256 --threads 1 --backends torch torch-mm

Backends are registry names; ``torch-mm`` (defined here, for side-by-side timing) is the torch backend with
its GEMMs on ``torch.mm`` instead of its default fp32 CPU engine, oneDNN.

Workload: O-Voxels of the shared meshes (``../shared/assets/meshes``, or ``--meshes``) at
``--resolution``, in batches of ``--batch`` samples, or spherical shells when no mesh is available.
One step = encoder + teacher-forced decoder + losses + backward + AdamW step. Prints one row per
(batch, backend, precision, threads): voxels per step, median step time over ``--steps`` timed steps after
``--warmup``, voxels/s, peak memory (CUDA), and the ratio to the first row of the same batch size.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from trellis2.models.presets import preset_kwargs
from trellis2.registry import SPARSE_CONV_BACKENDS
from trellis2.cli import run_main

# torch, the sparse backends and the SC-VAE are imported inside the functions that use them, which run after
# the arguments are read: --help answers without loading them

DEFAULT_MESHES = ("bunny.ply", "fandisk.obj", "quadknot.obj", "teapot.stl")


def register_torch_mm_backend() -> None:
    """Register ``torch-mm``: the torch backend with every GEMM on ``torch.mm`` (MKL on x86 CPUs)."""
    from trellis2.sparse.backends.torch_backend import TorchBackend

    if "torch-mm" in SPARSE_CONV_BACKENDS:
        return

    class TorchMMBackend(TorchBackend):
        name = "torch-mm"

        def __init__(self):
            super().__init__(gemm="mm")

    SPARSE_CONV_BACKENDS.register("torch-mm")(TorchMMBackend)


def shell_ovoxel_feats(res: int, seed: int):
    import torch

    g = torch.Generator().manual_seed(seed)
    ax = torch.arange(res)
    xyz = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    d = ((xyz.float() + 0.5 - res / 2) ** 2).sum(-1).sqrt()
    coords = xyz[(d - res * 0.4).abs() < 0.9]
    feats = torch.cat([torch.rand(len(coords), 3, generator=g), (torch.rand(len(coords), 3, generator=g) > 0.7).float()], 1)
    return coords, feats, f"shell{res}"


def mesh_ovoxel_feats(path: Path, res: int):
    import torch

    from trellis2.ovoxel import mesh_to_ovoxel
    from trellis2.ovoxel.asset import load_asset

    asset = load_asset(path)
    ov = mesh_to_ovoxel(np.asarray(asset.vertices), np.asarray(asset.faces), res)
    return ov.coords.to(torch.int64), torch.cat([ov.dual_vertices.float(), ov.flags.float()], 1), path.stem


def make_batches(samples, batch: int):
    import torch

    from trellis2 import sparse as sp

    out = []
    for i in range(0, len(samples) - batch + 1, batch):
        group = samples[i : i + batch]
        coords = torch.cat([torch.cat([torch.full((len(c), 1), b), c], 1) for b, (c, _, _) in enumerate(group)]).to(torch.int32)
        feats = torch.cat([f for _, f, _ in group])
        out.append(({"shape": sp.SparseTensor(feats, coords), "keys": [n for _, _, n in group]}, [n for _, _, n in group]))
    return out


def bench(system, batches, device, steps: int, warmup: int, dtype):
    import torch

    opt = torch.optim.AdamW(system.parameters(), lr=1e-4, weight_decay=0.0)
    times = []
    voxels = 0
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for i in range(warmup + steps):
        batch = batches[i % len(batches)][0]
        batch = {"shape": batch["shape"].to(device), "keys": batch["keys"]}
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
            loss = system.compute_losses(batch, train=True)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
            voxels += batch["shape"].num_voxels
    med = statistics.median(times)
    mean_vox = voxels / steps
    mem = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else float("nan")
    return mean_vox, med, mean_vox / med, mem


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny", choices=("tiny", "small", "paper"))
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--meshes", nargs="*", default=None, help="mesh files (default: the shared meshes)")
    p.add_argument("--max-meshes", type=int, default=4)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4])
    p.add_argument("--backends", nargs="+", default=["torch"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", nargs="+", choices=("fp32", "bf16"), default=["fp32"])
    p.add_argument("--threads", type=int, nargs="+", default=[2], help="CPU thread counts to compare")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--checkpoint", action="store_true", help="gradient checkpointing of every block")
    args = p.parse_args(argv)

    import torch

    from trellis2 import sparse as sp
    from trellis2.systems.scvae import ShapeVAE

    register_torch_mm_backend()
    device = torch.device(args.device)
    shared = Path(__file__).resolve().parents[2] / "shared" / "assets" / "meshes"
    paths = [Path(m) for m in args.meshes] if args.meshes else [
        shared / n for n in DEFAULT_MESHES if (shared / n).is_file()]
    samples = []
    for path in paths[: args.max_meshes]:
        try:
            samples.append(mesh_ovoxel_feats(path, args.resolution))
        except Exception as exc:  # noqa: BLE001 - a mesh the converter rejects is just left out
            print(f"# skipped {path.name}: {exc}", file=sys.stderr)
    if not samples:
        samples = [shell_ovoxel_feats(args.resolution, s) for s in range(max(args.batch))]
    while len(samples) < max(args.batch):
        samples = samples + samples
    enc = {"name": "scvae_encoder", **preset_kwargs("scvae_encoder", args.preset), "use_checkpoint": args.checkpoint}
    dec = {"name": "scvae_shape_decoder", "resolution": args.resolution, **preset_kwargs("scvae_shape_decoder", args.preset),
           "use_checkpoint": args.checkpoint}
    torch.manual_seed(0)
    system = ShapeVAE({"encoder": enc, "decoder": dec}).to(device)
    n_params = sum(q.numel() for q in system.parameters())
    print(f"# shape SC-VAE preset={args.preset} ({n_params / 1e6:.2f} M parameters), R={args.resolution}, "
          f"device={device}, samples={[n for _, _, n in samples[: max(args.batch)]]}")
    print("| backend | precision | threads | batch | voxels/step | step s | voxels/s | peak GiB | ratio |")
    print("|---|---|---|---|---|---|---|---|---|")
    base = {}
    threads = args.threads if device.type == "cpu" else [torch.get_num_threads()]
    for b in args.batch:
        batches = make_batches(samples, b)
        for backend in args.backends:
            for precision in args.precision:
                for n_threads in threads:
                    torch.set_num_threads(n_threads)
                    dtype = torch.bfloat16 if precision == "bf16" else None
                    row = f"| {backend} | {precision} | {n_threads} | {b} |"
                    try:
                        with sp.use_backend(backend):
                            vox, sec, rate, mem = bench(system, batches, device, args.steps, args.warmup, dtype)
                    except Exception as exc:  # noqa: BLE001 - report an unavailable backend and go on
                        print(f"{row} – | – | failed: {type(exc).__name__}: {str(exc)[:60]} | – | – |", flush=True)
                        continue
                    base.setdefault(b, rate)
                    print(f"{row} {vox:,.0f} | {sec:.3f} | {rate:,.0f} | {mem:.2f} | {rate / base[b]:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    run_main(main)
