"""Build, check and time the ``triton`` sparse-conv backend against the ``torch`` backend on one GPU.

Runs unattended and prints one table. Steps:
1. build: compiles and autotunes the kernels on a warm-up case;
2. check: forward and gradients (input, weight, bias) of ``triton`` vs ``torch`` on the same GPU for
   several shapes / dtypes (fp32 with TF32 off: ≤ 1e-5 relative; fp16/bf16: ≤ 1e-2), plus a dense
   ``conv3d`` reference on a small grid;
3. time: min-of-N forward and forward+backward (CUDA events) on spherical shells, triton vs the torch
   backend's algorithms, with effective TFLOP/s (2·pairs·Ci·Co / t, active pairs only).

Exit status is 1 if a check fails. ``--json PATH`` also writes the rows. On a machine without a GPU,
``--device cpu`` runs tiny cases under ``TRITON_INTERPRET=1`` to exercise the script itself.

    python tools/check_triton_gpu.py                 # default suite (a few minutes on an H100)
    python tools/check_triton_gpu.py --quick         # ~1 minute
    TRITON_INTERPRET=1 python tools/check_triton_gpu.py --device cpu
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bench_sparse_conv import shell_coords  # the sibling tool (this script's folder is first on sys.path)
from trellis2.cli import run_main

if TYPE_CHECKING:  # annotations only
    import torch

# torch and the sparse backends are imported inside the functions that use them, which run after the
# arguments are read: --help answers without loading them


def sync(device):
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, repeats: int) -> float:
    """Min-of-N seconds (CUDA events on GPU)."""
    import torch

    best = math.inf
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize(device)
            best = min(best, start.elapsed_time(end) / 1e3)
        else:
            t = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t)
    return best


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm().clamp(min=1e-30))


def conv_and_grads(backend, x0, w0, b0, nmap, g):
    import torch

    x = x0.clone().requires_grad_()
    w = w0.clone().requires_grad_()
    b = None if b0 is None else b0.clone().requires_grad_()
    out = backend.submanifold_conv3d(x, w, b, nmap)
    grads = torch.autograd.grad(out, [t for t in (x, w, b) if t is not None], g)
    return [out, *grads]


def dense_reference(feats, coords, weight, bias):
    import torch.nn.functional as F

    c = coords.long()
    ext = (c[:, 1:].max(0).values + 1).tolist()
    dense = feats.new_zeros(1, feats.shape[1], *ext)
    dense[0, :, c[:, 1], c[:, 2], c[:, 3]] = feats.t()
    out = F.conv3d(dense, weight.permute(0, 4, 1, 2, 3), bias, padding=1)
    return out[0, :, c[:, 1], c[:, 2], c[:, 3]].t()


def checks(device, quick: bool, interpret: bool) -> list[dict]:
    import torch

    from trellis2.sparse import build_neighbor_map
    from trellis2.sparse.backends.torch_backend import TorchBackend
    from trellis2.sparse.backends.triton_backend import TritonBackend

    rows = []
    cases = [  # (shell res, Ci, Co, dtype, bias, splitk)
        (12, 24, 40, torch.float32, True, None),
        (12, 16, 16, torch.bfloat16, False, None),
        (12, 32, 8, torch.float16, True, 2),
    ]
    if not interpret:
        cases += [
            (32, 64, 64, torch.float32, True, None),
            (32, 64, 64, torch.bfloat16, True, None),
            (64, 128, 128, torch.float16, False, None),
            (64, 24, 40, torch.float32, False, 4),
            (16, 256, 1024, torch.bfloat16, True, None),
        ]
        if not quick:
            cases += [(128, 64, 16, torch.bfloat16, True, None), (128, 128, 128, torch.float32, True, None)]
    for res, ci, co, dtype, bias, splitk in cases:
        coords = shell_coords(res).to(device)
        nmap = build_neighbor_map(coords)
        g = torch.Generator(device="cpu").manual_seed(res + ci)
        x = torch.randn(coords.shape[0], ci, generator=g).to(device, dtype)
        w = (torch.randn(co, 3, 3, 3, ci, generator=g) / math.sqrt(27 * ci)).to(device)
        b = torch.randn(co, generator=g).to(device) if bias else None
        go = torch.randn(coords.shape[0], co, generator=g).to(device, dtype)
        w_d, b_d = w.to(dtype), None if b is None else b.to(dtype)
        tri = conv_and_grads(TritonBackend(splitk=splitk), x, w_d, b_d, nmap, go)
        ref = conv_and_grads(TorchBackend("masked"), x, w_d, b_d, nmap, go)
        tol = 1e-5 if dtype == torch.float32 else 1e-2
        names = ["out", "grad_x", "grad_w"] + (["grad_b"] if bias else [])
        errs = {n: rel(a, r) for n, a, r in zip(names, tri, ref)}
        dense_err = float("nan")
        if res <= 32:
            dense = dense_reference(x.double(), coords, w_d.double(), None if b_d is None else b_d.double())
            dense_err = rel(tri[0], dense)
        ok = all(e <= tol for e in errs.values()) and (math.isnan(dense_err) or dense_err <= tol)
        rows.append(
            dict(kind="check", N=coords.shape[0], Ci=ci, Co=co, dtype=str(dtype).replace("torch.", ""),
                 splitk=splitk or "auto", tol=tol, dense_err=dense_err, ok=ok, **errs)
        )
        print(("ok  " if ok else "FAIL"), rows[-1], flush=True)
    return rows


def timings(device, quick: bool, interpret: bool, repeats: int) -> list[dict]:
    import torch

    from trellis2.sparse import build_neighbor_map
    from trellis2.sparse.backends.torch_backend import TorchBackend
    from trellis2.sparse.backends.triton_backend import TritonBackend

    rows = []
    if interpret:
        cases = [(12, 32, 32, torch.float32)]
    elif quick:
        cases = [(64, 64, 64, torch.bfloat16), (256, 64, 64, torch.float32), (256, 64, 64, torch.bfloat16)]
    else:
        cases = [
            (64, 256, 256, torch.bfloat16),
            (128, 128, 128, torch.bfloat16),
            (128, 128, 128, torch.float32),
            (256, 64, 64, torch.float32),
            (256, 64, 64, torch.bfloat16),
            (256, 128, 128, torch.bfloat16),
            (512, 64, 64, torch.bfloat16),
            (16, 1024, 4096, torch.bfloat16),
            (32, 512, 2048, torch.bfloat16),
        ]
    impls = [
        ("triton", TritonBackend()),
        ("triton-tf32", TritonBackend(allow_tf32=True)),
        ("torch-masked", TorchBackend("masked")),
        ("torch-offset", TorchBackend("offset")),
    ]
    for res, ci, co, dtype in cases:
        coords = shell_coords(res).to(device)
        sync(device)
        t0 = time.perf_counter()
        nmap = build_neighbor_map(coords)
        sync(device)
        t_map = time.perf_counter() - t0
        pairs = nmap.num_pairs
        flops = 2 * pairs * ci * co
        g = torch.Generator(device="cpu").manual_seed(0)
        x = torch.randn(coords.shape[0], ci, generator=g).to(device, dtype)
        w = (torch.randn(co, 3, 3, 3, ci, generator=g) / math.sqrt(27 * ci)).to(device, dtype)
        base = None
        for name, be in impls:
            if name == "triton-tf32" and dtype != torch.float32:
                continue
            try:
                be.submanifold_conv3d(x, w, None, nmap)  # build plan / autotune
                sync(device)
                fwd = timed(lambda: be.submanifold_conv3d(x, w, None, nmap), device, repeats)
                xr = x.clone().requires_grad_()
                wr = w.clone().requires_grad_()

                def fb():
                    out = be.submanifold_conv3d(xr, wr, None, nmap)
                    out.backward(torch.ones_like(out))

                fb()
                sync(device)
                fwdbwd = timed(fb, device, repeats)
            except Exception as exc:  # report and continue: one failing config must not hide the rest
                print(f"timing {name} res={res} C={ci}->{co} {dtype} failed: {exc!r}", flush=True)
                continue
            if base is None and name == "torch-masked":
                base = fwd
            rows.append(
                dict(kind="time", impl=name, res=res, N=coords.shape[0], Ci=ci, Co=co,
                     dtype=str(dtype).replace("torch.", ""), map_ms=t_map * 1e3, fwd_ms=fwd * 1e3,
                     fwdbwd_ms=fwdbwd * 1e3, tflops=flops / fwd / 1e12)
            )
        for r in rows:
            if r["kind"] == "time" and r["res"] == res and r["Ci"] == ci and r["Co"] == co and r["dtype"] == str(dtype).replace("torch.", ""):
                masked = next((q["fwd_ms"] for q in rows if q.get("impl") == "torch-masked" and q["res"] == res
                               and q["Ci"] == ci and q["Co"] == co and q["dtype"] == r["dtype"]), None)
                r["speedup_vs_torch_masked"] = None if masked is None else masked / r["fwd_ms"]
        print(f"timed res={res} C={ci}->{co} {dtype}", flush=True)
    return rows


def print_tables(check_rows, time_rows) -> None:
    print("\n| N | Ci→Co | dtype | split-K | out | grad_x | grad_w | grad_b | vs dense | tol | ok |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in check_rows:
        f = lambda k: "—" if k not in r or (isinstance(r[k], float) and math.isnan(r[k])) else f"{r[k]:.1e}"  # noqa: E731
        print(f"| {r['N']:,} | {r['Ci']}→{r['Co']} | {r['dtype']} | {r['splitk']} | {f('out')} | {f('grad_x')} | "
              f"{f('grad_w')} | {f('grad_b')} | {f('dense_err')} | {r['tol']:.0e} | {'yes' if r['ok'] else 'NO'} |")
    print("\n| shell | N | Ci→Co | dtype | impl | map ms | fwd ms | fwd+bwd ms | TFLOP/s | fwd speed-up vs torch-masked |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in time_rows:
        s = r.get("speedup_vs_torch_masked")
        print(f"| R={r['res']} | {r['N']:,} | {r['Ci']}→{r['Co']} | {r['dtype']} | {r['impl']} | {r['map_ms']:.1f} | "
              f"{r['fwd_ms']:.2f} | {r['fwdbwd_ms']:.2f} | {r['tflops']:.2f} | {'—' if s is None else f'{s:.1f}x'} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--no-timing", action="store_true")
    args = p.parse_args(argv)
    import torch

    from trellis2.sparse.backends.triton_backend import triton_available

    if not triton_available():
        print("triton is not importable")
        return 2
    device = torch.device(args.device)
    interpret = device.type != "cuda"
    if device.type == "cuda" and not torch.cuda.is_available():
        print("no CUDA device; use --device cpu with TRITON_INTERPRET=1 to exercise the script")
        return 2
    if interpret and os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        print("--device cpu needs TRITON_INTERPRET=1")
        return 2
    import triton

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (Triton interpreter)"
    print(f"# {name}; torch {torch.__version__}; triton {triton.__version__}", flush=True)
    t0 = time.perf_counter()
    check_rows = checks(device, args.quick, interpret)
    t_checks = time.perf_counter() - t0
    time_rows = [] if args.no_timing else timings(device, args.quick, interpret, 3 if interpret else args.repeats)
    print_tables(check_rows, time_rows)
    print(f"\n# checks took {t_checks:.0f} s (includes kernel compilation and autotuning)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"device": name, "checks": check_rows, "timings": time_rows}, indent=1))
    failed = [r for r in check_rows if not r["ok"]]
    if failed:
        print(f"{len(failed)} check(s) FAILED")
        return 1
    print("all checks passed")
    return 0


if __name__ == "__main__":
    run_main(main)
