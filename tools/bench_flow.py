"""Benchmark the flow DiTs: training throughput (forward + backward) and activation memory.

Workloads: the dense SS flow (``ss_flow``, 16³ = 4096 tokens per sample) and the sparse shape flow
(``shape_flow``) at 1 K and 4 K tokens per sample (two samples of n and 3n/4 tokens at random voxels of
a 64³ grid, so the variable-length path is the one measured); image tokens 1029 x cond_channels
(DINOv3 at 512 px). For every (model, preset, tokens) group the first row is the baseline (fp32,
``sdpa``, no checkpointing) and the others change one thing: bf16 autocast, the ``reference``
attention backend, all blocks checkpointed. Columns: min-of-N step time, tokens/s, the ratio of the
step time to the group's baseline (wall clock and process CPU time, which is robust to other load on a
shared machine), and the bytes autograd saves for backward (activation memory,
:class:`trellis2.models.dit.SavedTensorMeter`; on CUDA also the peak allocation).

Examples::

    python tools/bench_flow.py                          # default: tiny presets (about 1.5 CPU-minutes)
    python tools/bench_flow.py --presets tiny small     # small presets too (many minutes on a CPU)
    python tools/bench_flow.py --presets small --models shape_flow --tokens 1024 --changes baseline checkpoint
    python tools/bench_flow.py --device cuda --threads 4 --presets tiny small --repeats 5
    python tools/bench_flow.py --presets small --models ss_flow --changes bf16 --repeats 0   # one step each
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import TYPE_CHECKING, Callable

from trellis2.models.presets import preset_kwargs
from trellis2.cli import run_main

if TYPE_CHECKING:  # annotations only
    import torch

    from trellis2.sparse import SparseTensor

# torch and the models are imported inside the functions that use them, which run after the arguments are
# read: --help and a bad argument answer without loading them

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    tqdm = None

COND_TOKENS = 1029  # DINOv3 tokens at 512 px


def sparse_input(tokens: int, channels: int, device: torch.device, seed: int = 0, grid: int = 64) -> SparseTensor:
    """Two samples of ``tokens`` and ``3·tokens/4`` distinct voxels of a ``grid³`` grid (sorted)."""
    import torch

    from trellis2.sparse import SparseTensor

    g = torch.Generator().manual_seed(seed)
    coords = []
    for b, n in enumerate((tokens, tokens * 3 // 4)):
        idx = torch.randperm(grid ** 3, generator=g)[:n].sort().values
        coords.append(torch.stack([torch.full((n,), b), idx // grid ** 2, idx // grid % grid, idx % grid], 1))
    coords = torch.cat(coords).int()
    return SparseTensor(torch.randn(coords.shape[0], channels, generator=g), coords).to(device)


def make_step(name: str, preset: str, tokens: int, attn: str, ckpt: bool | int, dtype: str,
              device: torch.device) -> tuple[Callable[[], None], torch.nn.Module, int]:
    """A closure running one forward + backward, the model, and the step's token count. ``ckpt``: True
    checkpoints every block, an int k the first k blocks (elastic checkpointing at a fixed k); ``dtype``:
    ``float32``, or the autocast dtype's name."""
    import torch

    from trellis2.models import build

    dtype = getattr(torch, dtype)
    model = build(name, preset=preset, attn_backend=attn).to(device).train()
    with torch.no_grad():  # non-degenerate weights: the official init zeroes the head
        model.out_layer.weight.normal_(std=0.02)
        model.adaLN_modulation[1].weight.normal_(std=0.02)
    if ckpt is True:
        model.set_grad_checkpointing(True)
    elif ckpt:
        model.checkpoint_blocks = int(ckpt)
    g = torch.Generator().manual_seed(1)
    if name == "ss_flow":
        R = model.resolution
        x = torch.randn(1, model.in_channels, R, R, R, generator=g).to(device)
        n_tokens, B = R ** 3, 1
    else:
        x = sparse_input(tokens, model.in_channels, device)
        n_tokens, B = x.num_voxels, x.batch_size
    t = (torch.rand(B, generator=g) * 1000).to(device)
    cond = torch.randn(B, COND_TOKENS, model.cond_channels, generator=g).to(device)

    def step() -> None:
        model.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32):
            out = model(x, t, cond)
            out = out if isinstance(out, torch.Tensor) else out.feats
            loss = out.float().square().mean()
        loss.backward()

    return step, model, n_tokens


def measure(step: Callable[[], None], model: torch.nn.Module, device: torch.device,
            repeats: int) -> tuple[float, float, int, int]:
    """(min wall seconds, min process-CPU seconds, saved-activation bytes, CUDA peak bytes or 0) of a step.

    The first step (the warm-up) also counts the saved activations; ``repeats=0`` reports that step's own
    time (first-call overheads included), for cases where one step takes many minutes (bf16 on CPUs
    without bf16 units)."""
    import torch

    from trellis2.models.dit import SavedTensorMeter

    meter = SavedTensorMeter(exclude=tuple(model.parameters()))
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        torch.cuda.synchronize(device)
    t0, c0 = time.perf_counter(), time.process_time()
    with meter.track():
        step()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    first_wall, first_cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else 0
    if repeats == 0:
        return first_wall, first_cpu, meter.bytes, peak
    wall = cpu = float("inf")
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu, meter.bytes, peak


CHANGES = {
    "baseline": dict(change="baseline (fp32, sdpa)"),
    "bf16": dict(dtype="bfloat16", change="bf16 autocast"),
    "reference": dict(attn="reference", change="reference attention"),
    "checkpoint": dict(ckpt=True, change="all blocks checkpointed"),
}


def cases(models: list[str], presets: list[str], tokens: list[int], changes: list[str],
          elastic_k: list[int] = ()) -> list[dict]:
    """Per (model, preset, tokens) group: the baseline, then one row per other change, then one row per
    elastic k (the first k blocks checkpointed)."""
    out = []
    workloads = [(m, 4096) for m in models if m == "ss_flow"] + \
        [(m, n) for m in models if m != "ss_flow" for n in tokens]
    for preset in presets:
        for name, n in workloads:
            base = dict(group=f"{name} {preset} {n}", name=name, preset=preset, tokens=n, attn="sdpa",
                        ckpt=False, dtype="float32")
            out.extend({**base, **CHANGES[c]} for c in ["baseline"] + [c for c in changes if c != "baseline"])
            out.extend({**base, "ckpt": k, "change": f"first {k} blocks checkpointed"} for k in elastic_k
                       if 0 < k <= preset_kwargs(name, preset)["num_blocks"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", default=["ss_flow", "shape_flow"], choices=["ss_flow", "shape_flow"])
    ap.add_argument("--presets", nargs="+", default=["tiny"], help="e.g. tiny small (small: minutes per step on CPU)")
    ap.add_argument("--tokens", nargs="+", type=int, default=[1024, 4096], help="sparse tokens per sample")
    ap.add_argument("--changes", nargs="+", default=list(CHANGES), choices=list(CHANGES))
    ap.add_argument("--elastic-k", nargs="*", type=int, default=[],
                    help="also time k checkpointed blocks (elastic checkpointing), e.g. 1 2 3: memory against k")
    ap.add_argument("--repeats", type=int, default=1,
                    help="timed steps per case after the warm-up (min); 0: time the warm-up step itself")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: steadiest on a shared CPU)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    if args.repeats < 0:
        ap.error(f"--repeats must be >= 0, got {args.repeats}")
    import torch

    from trellis2.sparse.cpu import cpu_model, matmul_gflops

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "")
          + f", load average {load:.1f}")
    if device.type == "cpu":
        rates = {dt: matmul_gflops(dt, threads=args.threads) for dt in (torch.float32, torch.bfloat16)}
        print(f"{cpu_model()}: torch.mm fp32 {rates[torch.float32]:.1f} GFLOP/s, bf16 {rates[torch.bfloat16]:.1f} "
              f"GFLOP/s at {args.threads} thread(s) (the bf16 rows run at this rate)")
    todo = cases(args.models, args.presets, args.tokens, args.changes, args.elastic_k)
    rows, baseline = [], {}
    it = tqdm(todo, desc="flow bench", file=sys.stderr) if tqdm is not None else todo
    for c in it:
        step, model, n_tokens = make_step(c["name"], c["preset"], c["tokens"], c["attn"], c["ckpt"], c["dtype"], device)
        wall, cpu, saved, peak = measure(step, model, device, args.repeats)
        params = sum(p.numel() for p in model.parameters())
        del step, model
        if c["change"].startswith("baseline"):
            baseline[c["group"]] = (wall, cpu)
        rows.append((c, params, n_tokens, wall, cpu, saved, peak))
    cuda = device.type == "cuda"
    head = ("| model | preset | params | tokens/step | case | wall ms | tokens/s (wall) | cpu ms | tokens/s (cpu) "
            "| ratio (wall) | ratio (cpu) | saved MiB |" + (" peak MiB |" if cuda else ""))
    print()
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for c, params, n_tokens, wall, cpu, saved, peak in rows:
        bw, bc = baseline[c["group"]]
        line = (f"| {c['name']} | {c['preset']} | {params / 1e6:.2f} M | {n_tokens} | {c['change']} | "
                f"{wall * 1e3:.0f} | {n_tokens / wall:,.0f} | {cpu * 1e3:.0f} | {n_tokens / cpu:,.0f} | "
                f"{wall / bw:.2f} | {cpu / bc:.2f} | {saved / 2 ** 20:.1f} |")
        if cuda:
            line += f" {peak / 2 ** 20:.0f} |"
        print(line)
    return 0


if __name__ == "__main__":
    run_main(main)
