"""What the CPU is and how fast it multiplies matrices in a given dtype (start-up checks)."""

from __future__ import annotations

import platform
import time
from pathlib import Path

import torch

__all__ = ["cpu_model", "matmul_gflops"]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else :func:`platform.processor`)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown CPU"


def matmul_gflops(dtype: torch.dtype, size: int = 256, min_seconds: float = 0.05) -> float:
    """Measured GFLOP/s of a ``size × size`` matrix product in ``dtype`` on the CPU (at least ``min_seconds``)."""
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=generator).to(dtype)
    b = torch.randn(size, size, generator=generator).to(dtype)
    torch.mm(a, b)  # warm-up
    runs, start = 0, time.perf_counter()
    while True:
        torch.mm(a, b)
        runs += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return 2.0 * size**3 * runs / elapsed / 1e9
