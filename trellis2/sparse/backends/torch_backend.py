"""Pure-PyTorch submanifold convolution: masked grouped GEMM on any device, fast on CPU.

Algorithms (``TorchBackend(algorithm=...)``; ``"auto"`` picks per call by a cost estimate):

``"masked"`` — the masked-implicit-GEMM idea on CPU. Every voxel has a neighbour mask (which of the
V offsets are present). Voxels are sorted by their mask (Gray-code order, so similar masks are
adjacent) and cut greedily into blocks whose union mask pads at most ``pad_tolerance`` of the active
pairs. For a block with union offsets ``u`` (|u| = k) one gather builds ``A = [rows, k·Ci]`` from the
neighbours' features (missing ones read a zero row) and one GEMM ``A @ W[u].reshape(k·Ci, Co)``
writes the block's outputs — no scatter, no per-offset accumulation (bf16 accumulates in fp32
inside the GEMM), and the work per row is one long dot product (K = k·Ci ≈ 18·Ci on surfaces)
instead of V short ones. Blocks are processed in row chunks so ``A`` stays in L2 (``chunk_bytes``);
each chunk's GEMM writes a small tile that is scattered straight to its output rows (output
stationary: no per-offset accumulation, no index_add, no sorted copy of the output). On CPU the
gather and the scatter are compiled row copies (the gather prefetches ahead and reads a zero row for
a missing neighbour without a padded copy of the input), the output lives on huge pages, and fp32
union weights are contiguous slices of one offset-major copy of the weight. For half types on CPU
the chunk heights are quantised so oneDNN's per-shape kernel cache does not thrash.
Backward: ``grad_in`` is the same grouped GEMM on ``grad_out`` with the flipped, transposed kernel
(the map is symmetric, so a voxel's mask is the same for both), ``grad_W[u] += Aᵀ · grad_out[rows]``
with ``A`` re-gathered (nothing but the input and the weight is saved).

``"offset"`` — gather-GEMM-scatter per kernel offset (the centre is a plain GEMM), accumulating in
fp32 for half types. Better when the weight is large compared with the number of voxels (the masked
algorithm copies ``W[u]`` for each distinct block union).

GEMMs (``TorchBackend(gemm=...)``, see :class:`Gemm`): fp32 on CPU runs on oneDNN's matmul primitive
by default, ``torch.mm`` (MKL) otherwise; MKL's fp32 kernels stay at AVX2 width on AMD CPUs, so on an
AVX-512 EPYC this alone makes the masked forward ~1.8× faster (``docs/benchmarks.md``).

All outputs are written by GEMMs into disjoint rows or accumulated in a fixed order, so results are
bitwise reproducible at a fixed thread count.

The grouping plan is built once per neighbour map (Numba on CPU) and memoised on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from ...registry import SPARSE_CONV_BACKENDS
from ..cpu import cpu_model, onednn_available, onednn_mm, onednn_supports
from ..neighbor import NeighborMap, numba_threads, radix_argsort
from ._rows import RowGather, RowScatter, new_rows
from .base import SparseConvBackend

__all__ = [
    "TorchBackend",
    "MaskedPlan",
    "build_masked_plan",
    "masked_plan",
    "conv_masked",
    "conv_offset",
    "weight_grad_masked",
    "weight_grad_offset",
    "estimate_costs",
    "chunking_for",
    "KernelMatrices",
    "neighbor_masks",
    "Gemm",
    "GEMM_ENGINES",
]

import numba

DEFAULT_PAD_TOLERANCE = 0.1
DEFAULT_CHUNK_BYTES = 2 << 20
_HALF_TYPES = (torch.float16, torch.bfloat16)
_STACK_MAX_ELEMS = 1 << 24  # offset-major weight copies up to 64 MB (fp32) per call
GEMM_ENGINES = ("auto", "mm", "onednn")


def _check_gemm_engine(engine: str) -> None:
    if engine not in GEMM_ENGINES:
        raise ValueError(f"unknown GEMM engine {engine!r}; use one of {', '.join(GEMM_ENGINES)}")


class Gemm:
    """The matrix multiply of the CPU convolution: ``torch.mm`` or oneDNN's matmul primitive.

    ``torch.mm`` in fp32 on CPU is the BLAS PyTorch was built with (MKL on x86), whose single-precision
    kernels run at AVX2 width on AMD CPUs even where AVX-512 is present; oneDNN dispatches on the ISA,
    so on an AVX-512 EPYC its fp32 matmul is ~2× faster (``tools/bench_sparse_conv.py`` prints both).
    Half types already reach oneDNN through ``torch.mm``.

    ``engine``: ``"auto"`` — oneDNN for fp32 CPU tensors where PyTorch has it, ``torch.mm`` otherwise;
    ``"mm"`` — always ``torch.mm``; ``"onednn"`` — oneDNN for every CPU dtype (an error elsewhere).
    The choice is a rule, not a timing, so a run's results are bitwise reproducible.
    """

    def __init__(self, engine: str, dtype: torch.dtype, device: torch.device):
        _check_gemm_engine(engine)
        if engine == "onednn" and not (device.type == "cpu" and onednn_available()):
            raise ValueError(f"the oneDNN GEMM needs CPU tensors and a PyTorch build with mkldnn (got {device})")
        if engine == "onednn" and not onednn_supports(dtype):
            raise ValueError(f"oneDNN has no {dtype} matmul on this CPU ({cpu_model()}); use gemm='mm' or 'auto'")
        if engine == "auto":
            engine = "onednn" if device.type == "cpu" and dtype == torch.float32 and onednn_available() else "mm"
        self.engine = engine
        self._onednn = engine == "onednn"

    def mm(self, a: torch.Tensor, b: torch.Tensor, bias: Optional[torch.Tensor] = None,
           out: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``a @ b (+ bias)``; written into ``out`` by ``torch.mm``, a new tensor from oneDNN."""
        if self._onednn:
            return onednn_mm(a, b, bias)
        if bias is None:
            return torch.mm(a, b) if out is None else torch.mm(a, b, out=out)
        return torch.addmm(bias, a, b) if out is None else torch.addmm(bias, a, b, out=out)

    def mm_accumulate(self, a: torch.Tensor, b: torch.Tensor, acc: torch.Tensor, fresh: bool) -> None:
        """``acc = a @ b`` when ``fresh`` else ``acc += a @ b`` (``acc``'s dtype is the inputs')."""
        if self._onednn:
            prod = self.mm(a, b)
            if fresh:
                acc.copy_(prod)
            else:
                acc += prod
        elif fresh:
            torch.mm(a, b, out=acc)
        else:
            acc.addmm_(a, b)


# --- plan --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MaskedPlan:
    """Grouping of the rows of one neighbour map into masked blocks, cut into GEMM chunks.

    Attributes:
        order: (N,) int64, sorted position → row (rows sorted by neighbour mask).
        inverse: (N,) int64, row → sorted position.
        blocks: per block ``(start, end, union_id)`` in sorted positions.
        chunks: per GEMM ``(start, rows, union_id, gather_start)``: sorted rows ``start:start+rows``.
            The last chunk of a block is rounded up to a multiple of ``row_quantum`` rows (so few
            distinct GEMM shapes occur: oneDNN caches one kernel per shape); its extra rows gather
            zeros and their outputs are dropped.
        chunk_valid: per chunk, how many of its rows belong to its block (``rows`` but for the
            rounded-up last chunk of a block).
        unions: per union id, the (k,) int64 offset indices (ascending) on the map's device.
        union_sizes: k per union id.
        union_ranges: per union id ``(a, b)`` if its offsets are the contiguous range ``a..b-1`` else None.
        gather: (G,) int64 rows to gather, chunk by chunk, row-major over (row, union offset); ``N``
            marks a missing neighbour or a padding row (the zero row appended to the input).
        max_chunk_rows, row_quantum, pad_rows: chunking parameters.
        padded_pairs: Σ rows·k over blocks (≥ active pairs); executed_pairs: Σ over chunks.
        num_pairs: active pairs. num_switches: union changes along the chunk sequence.
    """

    order: torch.Tensor
    inverse: torch.Tensor
    blocks: list
    chunks: list
    chunk_valid: list
    unions: list
    union_sizes: list
    union_ranges: list
    gather: torch.Tensor
    max_chunk_rows: int
    row_quantum: int
    pad_rows: int
    padded_pairs: int
    executed_pairs: int
    num_pairs: int
    num_switches: int
    num_voxels: int
    volume: int

    @property
    def padding_ratio(self) -> float:
        return self.padded_pairs / max(1, self.num_pairs)

    @property
    def max_chunk_elems(self) -> int:
        """Largest ``rows · k`` of a chunk (gather-buffer rows)."""
        return max((rows * self.union_sizes[uid] for _, rows, uid, _ in self.chunks), default=0)


def neighbor_masks(table: torch.Tensor) -> torch.Tensor:
    """(N,) int64 bit mask of present offsets (bit v = column v); needs V <= 63."""
    v = table.shape[1]
    if v > 63:
        raise ValueError(f"neighbour masks need at most 63 offsets, got {v}")
    weights = torch.tensor([1 << i for i in range(v)], dtype=torch.int64, device=table.device)
    return ((table >= 0).to(torch.int64) * weights).sum(dim=1)


# --- compiled helpers (Numba, cached on disk) ---


@numba.njit(cache=True, nogil=True)
def _masks_and_popcounts(table):  # pragma: no cover - compiled
    n, v = table.shape
    masks = np.empty(n, np.int64)
    pops = np.empty(n, np.int64)
    gray = np.empty(n, np.int64)
    for i in range(n):
        m = 0
        c = 0
        for j in range(v):
            if table[i, j] >= 0:
                m |= 1 << j
                c += 1
        masks[i] = m
        pops[i] = c
        # read the mask as a Gray code and decode it (prefix XOR): similar masks sort together
        g = m
        s = 1
        while s < 64:
            g ^= g >> s
            s <<= 1
        gray[i] = g
    return masks, pops, gray


@numba.njit(cache=True, nogil=True)
def _segment_blocks(masks, pops, tol, min_rows, max_rows):  # pragma: no cover - compiled
    n = masks.shape[0]
    starts = np.empty(n + 1, np.int64)
    unions = np.empty(n, np.int64)
    nb = 0
    s = 0
    u = masks[0]
    sp = pops[0]
    for i in range(1, n):
        nu = u | masks[i]
        x = nu  # popcount of nu
        c = 0
        while x:
            x &= x - 1
            c += 1
        rows = i - s
        if (rows >= min_rows and c * (rows + 1) > (1.0 + tol) * (sp + pops[i])) or rows >= max_rows:
            starts[nb] = s
            unions[nb] = u
            nb += 1
            s = i
            u = masks[i]
            sp = pops[i]
        else:
            u = nu
            sp += pops[i]
    starts[nb] = s
    unions[nb] = u
    nb += 1
    starts[nb] = n
    return starts[: nb + 1].copy(), unions[:nb].copy()


@numba.njit(parallel=True, cache=True, nogil=True)
def _fill_gather(table, order, c_start, c_rows, c_valid, c_bits, c_k, c_gstart, missing, out):  # pragma: no cover
    for c in numba.prange(c_start.shape[0]):
        p = c_gstart[c]
        k = c_k[c]
        bits = c_bits[c]
        for r in range(c_rows[c]):
            if r < c_valid[c]:
                row = order[c_start[c] + r]
                for j in range(k):
                    t = table[row, bits[j]]
                    out[p] = t if t >= 0 else missing
                    p += 1
            else:
                for j in range(k):
                    out[p] = missing
                    p += 1


def build_masked_plan(
    nmap: NeighborMap,
    pad_tolerance: float = DEFAULT_PAD_TOLERANCE,
    min_block_rows: int = 32,
    max_chunk_rows: int = 512,
    row_quantum: int = 1,
    max_block_rows: int = 1 << 16,
) -> MaskedPlan:
    """Sort rows by neighbour mask, cut them into padded blocks and the blocks into GEMM chunks.

    A block is closed when adding the next row would pad more than ``pad_tolerance`` of its active
    pairs, but never before it has ``min_block_rows`` rows (each block costs a weight-slice copy and a
    GEMM call, so tiny blocks are slower than some padding) and always at ``max_block_rows``. Blocks
    are processed in chunks of at most ``max_chunk_rows`` rows, the last one rounded up to a multiple
    of ``row_quantum``.
    """
    table = nmap.table
    device = table.device
    n, v = table.shape
    if v > 63:
        raise ValueError(f"masked plans need at most 63 kernel offsets, got {v}")
    if max_chunk_rows < 1 or row_quantum < 1 or row_quantum > max_chunk_rows:
        raise ValueError(f"bad chunking: max_chunk_rows={max_chunk_rows}, row_quantum={row_quantum}")
    if n == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return MaskedPlan(empty, empty, [], [], [], [], [], [], empty, max_chunk_rows, row_quantum, 0, 0, 0, 0, 0, 0, v)
    table_np = np.ascontiguousarray(table.cpu().numpy())
    masks, pops, gray = _masks_and_popcounts(table_np)
    order = radix_argsort(gray, (1 << v) - 1)  # stable: deterministic plan
    starts, block_unions = _segment_blocks(
        masks[order], pops[order], float(pad_tolerance), int(min_block_rows), int(max_block_rows)
    )
    # distinct unions, in first-appearance order
    union_ids: dict[int, int] = {}
    union_bits_list: list[list[int]] = []
    block_uid = np.empty(len(block_unions), np.int64)
    for b, u in enumerate(block_unions.tolist()):
        uid = union_ids.get(u)
        if uid is None:
            uid = union_ids[u] = len(union_bits_list)
            union_bits_list.append([i for i in range(v) if (u >> i) & 1])
        block_uid[b] = uid
    union_k = np.array([len(bits) for bits in union_bits_list], np.int64)
    block_rows = np.diff(starts)
    # chunks: full chunks of max_chunk_rows, the remainder rounded up to the row quantum
    n_chunks = -(-block_rows // max_chunk_rows)
    c_block = np.repeat(np.arange(len(block_rows)), n_chunks)
    first = np.cumsum(n_chunks) - n_chunks
    c_index = np.arange(len(c_block)) - first[c_block]
    c_start = starts[:-1][c_block] + c_index * max_chunk_rows
    c_valid = np.minimum(max_chunk_rows, starts[1:][c_block] - c_start)
    c_rows = np.minimum(max_chunk_rows, -(-c_valid // row_quantum) * row_quantum)
    c_uid = block_uid[c_block]
    c_k = union_k[c_uid]
    c_gstart = np.zeros(len(c_block) + 1, np.int64)
    np.cumsum(c_rows * c_k, out=c_gstart[1:])
    union_flat = np.zeros((len(union_bits_list), v), np.int64)
    for uid, bits in enumerate(union_bits_list):
        union_flat[uid, : len(bits)] = bits
    gather = np.empty(int(c_gstart[-1]), np.int64)
    with numba_threads():
        _fill_gather(table_np, order, c_start, c_rows, c_valid, union_flat[c_uid], c_k, c_gstart, n, gather)
    inverse = np.empty(n, np.int64)
    inverse[order] = np.arange(n)
    ranges = [(bits[0], bits[-1] + 1) if bits[-1] - bits[0] + 1 == len(bits) else None for bits in union_bits_list]
    union_tensor = torch.from_numpy(union_flat).to(device)
    return MaskedPlan(
        order=torch.from_numpy(order).to(device),
        inverse=torch.from_numpy(inverse).to(device),
        blocks=list(zip(starts[:-1].tolist(), starts[1:].tolist(), block_uid.tolist())),
        chunks=list(zip(c_start.tolist(), c_rows.tolist(), c_uid.tolist(), c_gstart[:-1].tolist())),
        chunk_valid=c_valid.tolist(),
        unions=[union_tensor[uid, :k] for uid, k in enumerate(union_k.tolist())],
        union_sizes=union_k.tolist(),
        union_ranges=ranges,
        gather=torch.from_numpy(gather).to(device),
        max_chunk_rows=int(max_chunk_rows),
        row_quantum=int(row_quantum),
        pad_rows=int(max(0, (c_start + c_rows).max() - n)),
        padded_pairs=int((block_rows * union_k[block_uid]).sum()),
        executed_pairs=int(c_gstart[-1]),
        num_pairs=int(pops.sum()),
        num_switches=1 + int((c_uid[1:] != c_uid[:-1]).sum()),
        num_voxels=n,
        volume=v,
    )


def min_block_rows_for(co: int) -> int:
    """Smallest useful block for ``co`` output channels, ~2·Co rows in [32, 512]: every block copies
    and packs a (k·Ci, Co) weight slice, which takes about as long as ~15 rows of its GEMM (measured),
    so taller blocks pay for some padding."""
    return int(min(512, max(32, 1 << (2 * co - 1).bit_length())))


def chunking_for(ci: int, volume: int, dtype: torch.dtype, device: torch.device, chunk_bytes: int) -> tuple[int, int]:
    """``(max_chunk_rows, row_quantum)``: chunks whose gather buffer fits ``chunk_bytes`` at full
    union size; half types on CPU go through oneDNN, whose per-shape kernel cache (1024 entries) must
    not thrash, so their chunk heights are quantised to 8 values."""
    esize = torch.finfo(dtype).bits // 8
    rows = max(16, min(1024, chunk_bytes // max(1, volume * ci * esize)))
    rows = 1 << (rows.bit_length() - 1)
    quantum = max(1, rows // 8) if (dtype in _HALF_TYPES and device.type == "cpu") else 1
    return rows, quantum


def masked_plan(
    nmap: NeighborMap,
    pad_tolerance: float = DEFAULT_PAD_TOLERANCE,
    min_block_rows: int = 32,
    max_chunk_rows: int = 512,
    row_quantum: int = 1,
) -> MaskedPlan:
    """The memoised plan of ``nmap`` for these parameters."""
    key = ("torch_masked_plan", float(pad_tolerance), int(min_block_rows), int(max_chunk_rows), int(row_quantum))
    return nmap.derived(key, lambda m: build_masked_plan(m, pad_tolerance, min_block_rows, max_chunk_rows, row_quantum))


# --- kernels -----------------------------------------------------------------------------------------


class KernelMatrices:
    """Per-offset GEMM operands of a (Co, K, K, K, Ci) weight, as strided views where possible.

    ``forward``: ``offset(v)`` is ``W_v`` as (Ci, Co); ``grad_in``: ``offset(v)`` is ``W_{V-1-v}ᵀ`` as
    (Co, Ci) (the map is symmetric: a voxel's neighbour at ``v`` sees it at ``V-1-v``). ``union(...)``
    stacks the offsets of a block union into one (k·IN, OUT) matrix — a view for contiguous forward
    unions, a (k·Ci·Co) copy into ``buffer`` (``union_buffer(k)``, reused across blocks) otherwise.
    After :meth:`stack` (one offset-major copy of the weight, worth it when many unions are built)
    a union is k contiguous slices of that copy instead of k·Co strided rows of the weight.
    """

    def __init__(self, weight: torch.Tensor, grad_in: bool = False):
        co, ci = weight.shape[0], weight.shape[-1]
        self.w3 = weight.reshape(co, -1, ci)  # (Co, V, Ci), a view of the contiguous parameter
        self.volume = self.w3.shape[1]
        self.grad_in = grad_in
        self.in_ch, self.out_ch = (co, ci) if grad_in else (ci, co)
        self.stacked: Optional[torch.Tensor] = None

    def stack(self) -> None:
        """Keep the (V, IN, OUT) offset-major matrices (``stacked[v] = offset(v)``) for :meth:`union`."""
        if self.stacked is None:
            w = self.w3.flip(1) if self.grad_in else self.w3.permute(0, 2, 1)  # (Co, V, Ci) / (Co, Ci, V)
            self.stacked = (w.transpose(0, 1) if self.grad_in else w.permute(2, 1, 0)).contiguous()

    def offset(self, v: int) -> torch.Tensor:
        if self.grad_in:
            return self.w3[:, self.volume - 1 - v, :]
        return self.w3[:, v, :].t()

    def union_buffer(self, k: int) -> torch.Tensor:
        """Scratch space for :meth:`union` of up to ``k`` offsets."""
        return self.w3.new_empty(k * self.w3.shape[0] * self.w3.shape[2])

    def union(self, offsets: torch.Tensor, rng: Optional[tuple], buffer: Optional[torch.Tensor] = None) -> torch.Tensor:
        k = offsets.numel()
        co, ci = self.w3.shape[0], self.w3.shape[2]
        if buffer is None:
            buffer = self.union_buffer(k)
        if self.stacked is not None:
            if rng is not None:
                return self.stacked[rng[0] : rng[1]].view(k * self.in_ch, self.out_ch)
            m = buffer[: k * co * ci].view(k, co * ci)
            torch.index_select(self.stacked.view(self.volume, -1), 0, offsets, out=m)
            return m.view(k * self.in_ch, self.out_ch)
        if self.grad_in:  # (k, Co, Ci): row block j is W_{V-1-u_j}ᵀ
            m = buffer[: k * co * ci].view(k, co, ci)
            torch.index_select(self.w3.transpose(0, 1), 0, (self.volume - 1) - offsets, out=m)
            return m.view(k * co, ci)
        if rng is not None:
            return self.w3[:, rng[0] : rng[1], :].reshape(co, k * ci).t()  # a view
        m = buffer[: k * co * ci].view(co, k, ci)
        torch.index_select(self.w3, 1, offsets, out=m)
        return m.view(co, k * ci).t()


def conv_masked(
    x: torch.Tensor, w: KernelMatrices, bias: Optional[torch.Tensor], plan: MaskedPlan, gemm: Gemm
) -> torch.Tensor:
    """Masked grouped GEMM: ``x`` (N, IN) → (N, OUT).

    Per chunk: gather the rows' union neighbours into ``A`` (rows, k·IN), one GEMM into a small
    cache-resident tile, scatter the tile's valid rows to their output rows. Nothing of size N is
    written but the output itself (on huge pages, see :func:`~._rows.new_rows`).
    """
    n, ci = x.shape
    co = w.out_ch
    if n == 0:
        return x.new_empty(0, co)
    out = new_rows(n, co, x)
    a_buf = x.new_empty(plan.max_chunk_elems, ci)
    tile = x.new_empty(plan.max_chunk_rows, co)
    w_buf = w.union_buffer(max(plan.union_sizes))
    if plan.num_switches > 1 and w.w3.numel() <= _STACK_MAX_ELEMS and x.dtype not in _HALF_TYPES:
        w.stack()  # half types keep the transposed operand: CPU half GEMMs are far faster with it
    gather = RowGather(x, plan.gather, a_buf)
    scatter = RowScatter(plan.order, out)
    prev_uid = -1
    wg = None
    sizes = plan.union_sizes
    for (start, rows, uid, gstart), valid in zip(plan.chunks, plan.chunk_valid):
        k = sizes[uid]
        if uid != prev_uid:
            wg = w.union(plan.unions[uid], plan.union_ranges[uid], w_buf)
            prev_uid = uid
        a = gather.gather(gstart, rows * k).view(rows, k * ci)
        scatter.scatter(gemm.mm(a, wg, bias, out=tile[:rows]), start, valid)
    return out


def weight_grad_masked(x: torch.Tensor, grad_out: torch.Tensor, plan: MaskedPlan, gemm: Gemm) -> torch.Tensor:
    """(V, Ci, Co) ``grad_W[v] = Σ_rows x[nbr(row, v)]ᵀ grad_out[row]``, fp32 for half inputs.

    Per chunk the block's transposed gradient ``(Co, k·Ci) += grad_out[rows]ᵀ · A`` (both engines are
    faster with this orientation than with ``Aᵀ · grad_out``), flushed into ``grad_W`` when the union
    changes.
    """
    n, ci = x.shape
    co = grad_out.shape[1]
    v_total = plan.volume
    acc_dtype = torch.float32 if x.dtype in _HALF_TYPES else x.dtype
    gw = torch.zeros(v_total, ci * co, dtype=acc_dtype, device=x.device)
    if n == 0:
        return gw.view(v_total, ci, co)
    gs = grad_out.index_select(0, plan.order)
    if plan.pad_rows:  # padding rows gather zero inputs, so any finite grad rows do
        gs = torch.cat([gs, gs.new_zeros(plan.pad_rows, co)])
    gather = RowGather(x, plan.gather, x.new_empty(plan.max_chunk_elems, ci))
    acc_buf = torch.empty(max(plan.union_sizes) * ci * co, dtype=acc_dtype, device=x.device)
    part_buf = acc_buf if acc_dtype == x.dtype else torch.empty(acc_buf.numel(), dtype=x.dtype, device=x.device)
    sizes = plan.union_sizes
    acc = None
    prev_uid = -1

    def flush(uid: int, acc: torch.Tensor) -> None:
        rng = plan.union_ranges[uid]
        k = sizes[uid]
        part = acc.view(co, k, ci).permute(1, 2, 0).reshape(k, ci * co)
        if rng is not None:
            gw[rng[0] : rng[1]] += part
        else:
            gw.index_add_(0, plan.unions[uid], part)

    for start, rows, uid, gstart in plan.chunks:
        k = sizes[uid]
        fresh = uid != prev_uid
        if fresh:
            if acc is not None:
                flush(prev_uid, acc)
            acc = acc_buf[: k * ci * co].view(co, k * ci)
            prev_uid = uid
        a = gather.gather(gstart, rows * k).view(rows, k * ci)
        g_rows_t = gs[start : start + rows].t()
        if acc_dtype == x.dtype:
            gemm.mm_accumulate(g_rows_t, a, acc, fresh)
        else:
            part = gemm.mm(g_rows_t, a, out=part_buf[: k * ci * co].view(co, k * ci))
            if fresh:
                acc.copy_(part)
            else:
                acc += part
    flush(prev_uid, acc)
    return gw.view(v_total, ci, co)


def conv_offset(
    x: torch.Tensor, w: KernelMatrices, bias: Optional[torch.Tensor], nmap: NeighborMap, gemm: Gemm
) -> torch.Tensor:
    """Per-offset gather-GEMM-scatter: ``x`` (N, IN) → (N, OUT)."""
    n = x.shape[0]
    centre = w.volume // 2
    half = x.dtype in _HALF_TYPES
    out = gemm.mm(x, w.offset(centre))
    if half:
        out = out.float()
    if bias is not None:
        out += bias.to(out.dtype)
    if n == 0:
        return out.to(x.dtype)
    pairs = nmap.pair_lists()
    for v in range(w.volume):
        if v == centre:
            continue
        i_rows, o_rows = pairs.offset(v)
        if i_rows.numel() == 0:
            continue
        prod = gemm.mm(x.index_select(0, i_rows), w.offset(v))
        out.index_add_(0, o_rows, prod.float() if half else prod)
    return out.to(x.dtype)


def weight_grad_offset(x: torch.Tensor, grad_out: torch.Tensor, nmap: NeighborMap, gemm: Gemm) -> torch.Tensor:
    ci, co = x.shape[1], grad_out.shape[1]
    acc_dtype = torch.float32 if x.dtype in _HALF_TYPES else x.dtype
    v_total = nmap.volume
    gw = torch.zeros(v_total, ci, co, dtype=acc_dtype, device=x.device)
    centre = v_total // 2
    gw[centre] = gemm.mm(x.t(), grad_out).to(acc_dtype)
    if x.shape[0] == 0:
        return gw
    pairs = nmap.pair_lists()
    for v in range(v_total):
        if v == centre:
            continue
        i_rows, o_rows = pairs.offset(v)
        if i_rows.numel() == 0:
            continue
        gw[v] = gemm.mm(x.index_select(0, i_rows).t(), grad_out.index_select(0, o_rows)).to(acc_dtype)
    return gw


# --- algorithm choice ----------------------------------------------------------------------------------

# Cost model (seconds), fitted on a 2-core AVX-512 Xeon with 2 threads; only the ratio of the two
# estimates matters. gather: per byte gathered; flop: per GEMM flop (fp32 / half types); weight: per
# weight element copied and packed per block; scatter: per output element accumulated by index_add;
# call: per torch call in the Python loop.
_COST_GATHER_BYTE = 0.12e-9
_COST_FLOP = {torch.float32: 1 / 150e9, torch.float64: 1 / 60e9}
_COST_FLOP_HALF = 1 / 500e9
_COST_WEIGHT_ELEM = 0.2e-9
_COST_SCATTER_ELEM = 1.0e-9
_COST_CALL = 15e-6


def estimate_costs(plan: Optional[MaskedPlan], nmap: NeighborMap, ci: int, co: int, dtype: torch.dtype) -> dict:
    """Estimated seconds of one forward per algorithm (``masked`` absent when no plan)."""
    esize = torch.finfo(dtype).bits // 8
    flop = _COST_FLOP.get(dtype, _COST_FLOP_HALF)
    pairs = nmap.num_pairs
    n = nmap.num_voxels
    per_pair = ci * esize * _COST_GATHER_BYTE + 2 * ci * co * flop
    out = {
        "offset": pairs * per_pair + (pairs - n) * co * _COST_SCATTER_ELEM + nmap.volume * 3 * _COST_CALL,
    }
    if plan is not None:
        sizes = plan.union_sizes
        copied = sum(sizes[uid] for i, (_, _, uid, _) in enumerate(plan.chunks) if i == 0 or plan.chunks[i - 1][2] != uid)
        out["masked"] = plan.executed_pairs * per_pair + copied * ci * co * _COST_WEIGHT_ELEM + len(plan.chunks) * 2 * _COST_CALL
    return out


def choose_algorithm(plan: Optional[MaskedPlan], nmap: NeighborMap, ci: int, co: int, dtype: torch.dtype) -> str:
    costs = estimate_costs(plan, nmap, ci, co, dtype)
    return min(costs, key=costs.get)


# --- autograd ------------------------------------------------------------------------------------------


def _to_vio(weight: torch.Tensor) -> torch.Tensor:
    """(Co, K, K, K, Ci) → (V, Ci, Co) contiguous."""
    co, ci = weight.shape[0], weight.shape[-1]
    return weight.reshape(co, -1, ci).permute(1, 2, 0).contiguous()


class _SubMConv3dFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, bias, nmap, algorithm, pad_tolerance, chunk_bytes, gemm_engine):
        gemm = Gemm(gemm_engine, feats.dtype, feats.device)
        w = KernelMatrices(weight.to(feats.dtype))
        b = None if bias is None else bias.to(feats.dtype)
        ci, co = w.in_ch, w.out_ch
        plan = None
        if algorithm != "offset" and nmap.volume <= 63 and nmap.num_voxels:
            rows, quantum = chunking_for(max(ci, co), nmap.volume, feats.dtype, feats.device, chunk_bytes)
            plan = masked_plan(nmap, pad_tolerance, min_block_rows_for(max(ci, co)), rows, quantum)
        if algorithm == "auto":
            algorithm = choose_algorithm(plan, nmap, ci, co, feats.dtype)
        elif algorithm == "masked" and nmap.volume > 63:
            raise ValueError(f"the masked algorithm supports at most 63 kernel offsets, got {nmap.volume}")
        if algorithm == "masked" and plan is not None:
            out = conv_masked(feats, w, b, plan, gemm)
        else:
            algorithm = "offset"
            out = conv_offset(feats, w, b, nmap, gemm)
        ctx.save_for_backward(feats, weight)
        ctx.has_bias = bias is not None
        ctx.bias_dtype = None if bias is None else bias.dtype
        ctx.nmap = nmap
        ctx.plan = plan
        ctx.algorithm = algorithm
        ctx.gemm = gemm
        return out

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        grad_out = grad_out.contiguous().to(feats.dtype)
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        gx = gw = gb = None
        if need_x:
            w_back = KernelMatrices(weight.to(feats.dtype), grad_in=True)  # W'_v = W_{V-1-v}ᵀ
            if ctx.algorithm == "masked":
                gx = conv_masked(grad_out, w_back, None, ctx.plan, ctx.gemm)
            else:
                gx = conv_offset(grad_out, w_back, None, ctx.nmap, ctx.gemm)
        if need_w:
            if ctx.algorithm == "masked":
                g = weight_grad_masked(feats, grad_out, ctx.plan, ctx.gemm)
            else:
                g = weight_grad_offset(feats, grad_out, ctx.nmap, ctx.gemm)
            gw = g.permute(2, 0, 1).reshape(weight.shape).to(weight.dtype)
        if need_b and ctx.has_bias:
            acc = torch.float32 if grad_out.dtype in _HALF_TYPES else grad_out.dtype
            gb = grad_out.sum(dim=0, dtype=acc).to(ctx.bias_dtype)
        return gx, gw, gb, None, None, None, None, None


@SPARSE_CONV_BACKENDS.register("torch")
class TorchBackend(SparseConvBackend):
    """Pure-PyTorch backend (see module docstring). Works on every device; tuned for CPU."""

    name = "torch"

    def __init__(
        self,
        algorithm: str = "auto",
        pad_tolerance: float = DEFAULT_PAD_TOLERANCE,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        gemm: str = "auto",
    ):
        if algorithm not in ("auto", "masked", "offset"):
            raise ValueError(f"unknown algorithm {algorithm!r}; use 'auto', 'masked' or 'offset'")
        _check_gemm_engine(gemm)  # at construction: a wrong name fails before any work
        if not (0.0 <= pad_tolerance < math.inf):
            raise ValueError(f"pad_tolerance must be >= 0, got {pad_tolerance}")
        self.algorithm = algorithm
        self.pad_tolerance = pad_tolerance
        self.chunk_bytes = int(chunk_bytes)
        self.gemm = gemm

    def submanifold_conv3d(self, feats, weight, bias, neighbor_map):
        _check_args(feats, weight, bias, neighbor_map)
        return _SubMConv3dFunction.apply(
            feats.contiguous(), weight, bias, neighbor_map, self.algorithm, self.pad_tolerance, self.chunk_bytes,
            self.gemm,
        )


def _check_args(feats, weight, bias, nmap: NeighborMap) -> None:
    if feats.dim() != 2:
        raise ValueError(f"feats must be (N, Ci), got {tuple(feats.shape)}")
    if not feats.dtype.is_floating_point:
        raise TypeError(f"feats must be floating point, got {feats.dtype}")
    k = nmap.kernel_size
    if weight.dim() != 5 or tuple(weight.shape[1:4]) != (k, k, k) or weight.shape[4] != feats.shape[1]:
        raise ValueError(
            f"weight must be (Co, {k}, {k}, {k}, Ci={feats.shape[1]}) for this map, got {tuple(weight.shape)}"
        )
    if bias is not None and tuple(bias.shape) != (weight.shape[0],):
        raise ValueError(f"bias must be ({weight.shape[0]},), got {tuple(bias.shape)}")
    if feats.shape[0] != nmap.num_voxels:
        raise ValueError(f"feats has {feats.shape[0]} rows but the neighbour map {nmap.num_voxels}")
    if feats.device != nmap.device:
        raise ValueError(f"feats on {feats.device} but the neighbour map on {nmap.device}")
