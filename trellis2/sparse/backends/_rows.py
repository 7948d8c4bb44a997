"""Row copies of the CPU convolution: gather rows (a missing row reads zeros), scatter rows, and large
outputs on transparent huge pages.

The gather and the scatter are plain bit copies, compiled once per element width (Numba, cached on
disk): half types travel as int16, so one kernel serves every dtype of that width. On other devices
the same operations are ``index_select`` on the input with a zero row appended and ``index_copy_``.

A freshly allocated CPU tensor is backed lazily page by page; on a virtual machine each 4 KiB page
fault costs microseconds, so writing a new 67 MB output (a 263 K-voxel, 64-channel layer) spends more
time in the kernel than in the copy itself. :func:`new_rows` asks Linux for 2 MiB pages on such
allocations (``madvise(MADV_HUGEPAGE)``, a hint honoured when transparent huge pages are in
``madvise`` or ``always`` mode and ignored elsewhere).
"""

from __future__ import annotations

import ctypes
import sys

import numba
import numpy as np
import torch

__all__ = ["RowGather", "RowScatter", "new_rows"]

_MADV_HUGEPAGE = 14
_HUGE = 1 << 21
_MIN_HUGE_BYTES = 4 << 20


def _load_madvise():
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):  # pragma: no cover - exotic libc
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_madvise = _load_madvise()


def new_rows(n: int, c: int, like: torch.Tensor) -> torch.Tensor:
    """Uninitialised ``(n, c)`` tensor with ``like``'s dtype and device; large CPU ones on huge pages."""
    out = like.new_empty(n, c)
    nbytes = out.numel() * out.element_size()
    if _madvise is not None and out.device.type == "cpu" and nbytes >= _MIN_HUGE_BYTES:
        start = out.data_ptr()
        lo = (start + _HUGE - 1) & ~(_HUGE - 1)
        hi = (start + nbytes) & ~(_HUGE - 1)
        if hi > lo:
            _madvise(lo, hi - lo, _MADV_HUGEPAGE)  # a hint: failure changes nothing but speed
    return out


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _gather(src, idx, out):  # pragma: no cover - compiled
    n, c = src.shape
    for i in range(idx.shape[0]):
        j = idx[i]
        if j < n:
            for q in range(c):
                out[i, q] = src[j, q]
        else:
            for q in range(c):
                out[i, q] = 0


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _scatter(src, rows, out):  # pragma: no cover - compiled
    c = src.shape[1]
    for i in range(rows.shape[0]):
        r = rows[i]
        for q in range(c):
            out[r, q] = src[i, q]


_BITS = {2: torch.int16, 4: torch.int32, 8: torch.int64}


def _as_numpy(t: torch.Tensor) -> np.ndarray:
    """The bits of a contiguous 2-D CPU tensor as a NumPy array (half types as int16)."""
    if t.dtype in (torch.float32, torch.float64):
        return t.numpy()
    return t.view(_BITS[t.element_size()]).numpy()


class RowGather:
    """``dest[:m] = src[index[s : s + m]]`` for ``gather(s, m)``; an index equal to ``len(src)`` reads zeros.

    ``src`` (N, C) and ``dest`` (M, C) contiguous with one dtype, ``index`` int64 with values in [0, N].
    """

    def __init__(self, src: torch.Tensor, index: torch.Tensor, dest: torch.Tensor):
        _check_rows(src, dest)
        self.cpu = src.device.type == "cpu" and src.element_size() in _BITS
        self.index, self.dest = index, dest
        if self.cpu:
            self._src, self._index, self._dest = _as_numpy(src), index.numpy(), _as_numpy(dest)
        else:
            self._padded = torch.cat([src, src.new_zeros(1, src.shape[1])])

    def gather(self, s: int, m: int) -> torch.Tensor:
        if self.cpu:
            _gather(self._src, self._index[s : s + m], self._dest)
        else:
            torch.index_select(self._padded, 0, self.index[s : s + m], out=self.dest[:m])
        return self.dest[:m]


class RowScatter:
    """``out[index[s : s + m]] = values[:m]`` for ``scatter(s, m)``; ``index`` int64, distinct rows."""

    def __init__(self, values: torch.Tensor, index: torch.Tensor, out: torch.Tensor):
        _check_rows(values, out)
        self.cpu = out.device.type == "cpu" and out.element_size() in _BITS
        self.values, self.index, self.out = values, index, out
        if self.cpu:
            self._values, self._index, self._out = _as_numpy(values), index.numpy(), _as_numpy(out)

    def scatter(self, s: int, m: int) -> None:
        if self.cpu:
            _scatter(self._values[:m], self._index[s : s + m], self._out)
        else:
            self.out.index_copy_(0, self.index[s : s + m], self.values[:m])


def _check_rows(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.dim() != 2 or b.dim() != 2 or a.shape[1] != b.shape[1] or a.dtype != b.dtype:
        raise ValueError(f"row copies need 2-D tensors of one width and dtype, got {tuple(a.shape)} {a.dtype} "
                         f"and {tuple(b.shape)} {b.dtype}")
    if not (a.is_contiguous() and b.is_contiguous()):
        raise ValueError("row copies need contiguous tensors")
