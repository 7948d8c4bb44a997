"""Row copies of the CPU convolution: gather rows (a missing row reads zeros), scatter rows, and large
outputs on transparent huge pages.

The gather and the scatter are plain bit copies, compiled once per element width (Numba, cached on
disk): half types travel as int16, so one kernel serves every dtype of that width. The gather reads
rows scattered over an input larger than the caches, so it is bound by memory latency; it prefetches
the row it will copy ``_PREFETCH_AHEAD`` indices later (an LLVM ``prefetch`` intrinsic; where this
Numba/LLVM cannot compile it, the plain loop is used). On other devices the same operations are
``index_select`` on the input with a zero row appended and ``index_copy_``.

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
from llvmlite import binding as _llvm
from llvmlite import ir as _ir
from numba.core import cgutils as _cgutils
from numba.extending import intrinsic as _intrinsic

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


_PREFETCH_AHEAD = 16
_PREFETCH_NAME = "llvm.prefetch.p0" if _llvm.llvm_version_info[0] >= 15 else "llvm.prefetch.p0i8"


@_intrinsic
def _prefetch(typingctx, arr, idx):  # pragma: no cover - compiled
    """Prefetch (read, keep in all cache levels) the element ``idx`` of a 1-D array."""

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = _cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        i8p = _ir.IntType(8).as_pointer()
        i32 = _ir.IntType(32)
        fnty = _ir.FunctionType(_ir.VoidType(), [i8p, i32, i32, i32])
        fn = _cgutils.get_or_insert_function(builder.module, fnty, _PREFETCH_NAME)
        builder.call(fn, [builder.bitcast(ptr, i8p), _ir.Constant(i32, 0), _ir.Constant(i32, 3), _ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return numba.types.void(arr, idx), codegen


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _gather_plain(src, idx, out):  # pragma: no cover - compiled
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
def _gather_prefetch(src, idx, out):  # pragma: no cover - compiled
    n, c = src.shape
    m = idx.shape[0]
    flat = src.reshape(-1)
    line = max(1, 64 // src.itemsize)  # elements per cache line
    for i in range(m):
        if i + _PREFETCH_AHEAD < m:
            ahead = idx[i + _PREFETCH_AHEAD]
            if ahead < n:
                for q in range(0, c, line):
                    _prefetch(flat, ahead * c + q)
        j = idx[i]
        if j < n:
            for q in range(c):
                out[i, q] = src[j, q]
        else:
            for q in range(c):
                out[i, q] = 0


def _pick_gather():
    """The prefetching gather where it compiles and agrees with the plain one, else the plain one."""
    src = np.arange(12, dtype=np.float32).reshape(6, 2)
    idx = np.array([5, 6, 0] * 8, dtype=np.int64)
    expect = np.empty((24, 2), np.float32)
    _gather_plain(src, idx, expect)
    try:
        got = np.empty_like(expect)
        _gather_prefetch(src, idx, got)
    except Exception:  # pragma: no cover - Numba/LLVM without the intrinsic
        return _gather_plain
    return _gather_prefetch if np.array_equal(got, expect) else _gather_plain


_gather = _pick_gather()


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
    """``out[index[s : s + m]] = values[:m]`` for ``scatter(values, s, m)``; ``index`` int64, distinct rows.

    ``values`` is passed per call (a GEMM may return a new tile each time); contiguous, ``out``'s width
    and dtype.
    """

    def __init__(self, index: torch.Tensor, out: torch.Tensor):
        if out.dim() != 2 or not out.is_contiguous():
            raise ValueError(f"row copies need a contiguous 2-D output, got {tuple(out.shape)}")
        self.cpu = out.device.type == "cpu" and out.element_size() in _BITS
        self.index, self.out = index, out
        if self.cpu:
            self._index, self._out = index.numpy(), _as_numpy(out)

    def scatter(self, values: torch.Tensor, s: int, m: int) -> None:
        _check_rows(values, self.out)
        if self.cpu:
            _scatter(_as_numpy(values)[:m], self._index[s : s + m], self._out)
        else:
            self.out.index_copy_(0, self.index[s : s + m], values[:m])


def _check_rows(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.dim() != 2 or b.dim() != 2 or a.shape[1] != b.shape[1] or a.dtype != b.dtype:
        raise ValueError(f"row copies need 2-D tensors of one width and dtype, got {tuple(a.shape)} {a.dtype} "
                         f"and {tuple(b.shape)} {b.dtype}")
    if not (a.is_contiguous() and b.is_contiguous()):
        raise ValueError("row copies need contiguous tensors")
