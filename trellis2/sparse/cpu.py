"""What CPU a process runs on and how fast its matrix multiply is, per dtype.

Half-precision speed differs by two orders of magnitude between CPUs: with AMX (recent Xeons) a bf16
``torch.mm`` is several times faster than fp32, without AVX512-BF16/AMX (e.g. AMD EPYC Zen 3) it falls
back to a path some 50–100× slower than fp32. Benchmarks report these rates next to their
numbers, and the trainer can warn before a bf16 run that would crawl. Torch only, no other dependency.

fp32 ``torch.mm`` on x86 is MKL, whose single-precision kernels run at AVX2 width on AMD CPUs even
where AVX-512 is present; oneDNN (also inside PyTorch) dispatches on the ISA alone and is ~2× faster
there. :func:`onednn_mm` is that product, :func:`matmul_gflops` measures either engine.
"""

from __future__ import annotations

import functools
import platform
import time
from pathlib import Path
from typing import Optional, Union

import torch

__all__ = ["cpu_model", "matmul_gflops", "onednn_available", "onednn_supports", "onednn_mm"]

_CPUINFO = Path("/proc/cpuinfo")


def cpu_model(cpuinfo: Union[str, Path, None] = None) -> str:
    """The CPU's model name, e.g. ``"AMD EPYC 7B13"``.

    Read from the first ``model name`` line of ``cpuinfo`` (default ``/proc/cpuinfo``); where that file
    is missing or has no such line (macOS, Windows, some ARM kernels), :func:`platform.processor` or,
    failing that, the machine type (``"x86_64"``).
    """
    path = _CPUINFO if cpuinfo is None else Path(cpuinfo)
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def onednn_available() -> bool:
    """oneDNN's matmul primitive is callable from this PyTorch build (CPU builds with mkldnn)."""
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


@functools.lru_cache(maxsize=None)  # a fact of this CPU and build: probed once per dtype
def onednn_supports(dtype: torch.dtype) -> bool:
    """oneDNN's matmul primitive runs ``dtype`` on this CPU. bf16/fp16 need ISA support that CPUs
    without AVX512-BF16/AMX (e.g. an AVX2-only AMD EPYC) lack: there oneDNN refuses the primitive."""
    if not onednn_available():
        return False
    one = torch.ones(1, 1, dtype=dtype)
    try:
        torch.ops.mkldnn._linear_pointwise(one, one, None, "none", [], "")
    except RuntimeError:
        return False
    return True


def onednn_mm(a: torch.Tensor, b: torch.Tensor, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``a @ b (+ bias)`` of 2-D CPU tensors by oneDNN's matmul primitive, a new tensor.

    Row-major and transposed (column-major) operands are read in place; any other layout (a slice
    with a longer row stride) is copied first, since oneDNN's kernel for such strides is some 300×
    slower. Empty operands, which oneDNN rejects, go to ``torch.mm``.
    """
    if not (a.shape[0] and a.shape[1] and b.shape[1]):
        return torch.mm(a, b) if bias is None else torch.addmm(bias, a, b)
    return torch.ops.mkldnn._linear_pointwise(_dense(a), _dense(b).t(), bias, "none", [], "")


def _dense(t: torch.Tensor) -> torch.Tensor:
    """``t`` if it is row- or column-major without gaps, else a row-major copy."""
    if t.is_contiguous() or t.t().is_contiguous():
        return t
    return t.contiguous()


def matmul_gflops(
    dtype: torch.dtype = torch.float32,
    *,
    engine: str = "mm",
    threads: Optional[int] = None,
    min_seconds: float = 0.02,
    max_size: int = 1024,
    repeats: int = 3,
) -> float:
    """Measured matrix-multiply rate on the CPU in GFLOP/s (``2·n³ / t``, best of ``repeats``).

    The square size starts at 128 and doubles until one product takes ``min_seconds`` or the size
    reaches ``max_size``, so a slow dtype (bf16 without hardware support) is measured on a small
    product and the call stays short (well under a second on any CPU) whatever the rate.

    Args:
        dtype: a floating-point dtype (``torch.float32``, ``torch.bfloat16``, ...).
        engine: ``"mm"`` (``torch.mm``) or ``"onednn"`` (:func:`onednn_mm`; needs :func:`onednn_available`).
        threads: intra-op threads for the measurement (restored afterwards); None keeps the current.
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"matmul_gflops needs a floating-point torch dtype, got {dtype!r}")
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if engine not in ("mm", "onednn"):
        raise ValueError(f"unknown matmul engine {engine!r}; use 'mm' or 'onednn'")
    if engine == "onednn" and not onednn_available():
        raise ValueError("this PyTorch build has no oneDNN matmul (torch.backends.mkldnn is unavailable)")
    product = torch.mm if engine == "mm" else onednn_mm
    if repeats < 1 or max_size < 1 or not min_seconds > 0:
        raise ValueError(f"bad measurement settings: repeats={repeats}, max_size={max_size}, min_seconds={min_seconds}")
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(0)
        size = min(128, max_size)
        while True:
            a = torch.randn(size, size, generator=gen).to(dtype)
            b = torch.randn(size, size, generator=gen).to(dtype)
            product(a, b)  # warm-up: kernel selection, packing buffers
            t0 = time.perf_counter()
            product(a, b)
            elapsed = time.perf_counter() - t0
            if elapsed >= min_seconds or size >= max_size:
                break
            size = min(2 * size, max_size)
        best = elapsed
        for _ in range(repeats - 1):
            t0 = time.perf_counter()
            product(a, b)
            best = min(best, time.perf_counter() - t0)
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)
    return 2.0 * size**3 / max(best, 1e-9) / 1e9
