"""Triton kernels of the ``triton`` sparse-conv backend (masked implicit GEMM with split-K).

Imported by :mod:`.triton_backend` only, once per mode: whether ``triton.jit`` builds GPU kernels or
interpreter kernels is decided when this file is executed (Triton's ``runtime.interpret`` knob, which
the backend sets for that time), so the backend loads it under a mode-specific module name.

Layouts: ``x`` (N, IN) contiguous, ``w`` (V, IN, OUT) contiguous, neighbour table (N, V) int32 with
``-1`` for a missing neighbour, ``rows`` (N,) int32 = voxels sorted by neighbour mask, ``vk`` /
``vk_seg``: CSR list of the offsets present in each block of ``B1`` sorted rows (the union of the
block's masks). Accumulation is fp32; ``DOT_MODE`` 0 casts the operands of ``tl.dot`` to fp32 (needed
in the interpreter, which multiplies bf16 as raw bits: triton-lang/triton#11584).
"""

from __future__ import annotations

import triton
import triton.language as tl

INTERPRET = bool(triton.knobs.runtime.interpret)

# No triton standard-library @jit helpers (tl.cdiv, ...) are used: they are built as GPU or interpreter
# functions when triton is first imported, in whichever mode the process started.


def _configs_fwd():
    if INTERPRET:  # the interpreter cannot benchmark: exactly one config
        return [triton.Config({"B2": 64, "BK": 64}, num_warps=4, num_stages=1)]
    # few configs: every one is compiled per (B1, DOT_MODE, dtype); split-K is a runtime argument
    return [
        triton.Config({"B2": b2, "BK": bk}, num_warps=w, num_stages=st)
        for b2, bk, w, st in ((64, 32, 4, 3), (64, 64, 4, 3), (128, 32, 8, 3), (128, 64, 8, 3), (32, 32, 4, 4), (64, 32, 4, 4))
    ]


def _configs_wgrad():
    if INTERPRET:
        return [triton.Config({"B1": 64, "B2": 64, "BK": 64}, num_warps=4, num_stages=1)]
    return [
        triton.Config({"B1": b1, "B2": b2, "BK": bk}, num_warps=w, num_stages=3)
        for b1, b2, bk, w in ((64, 64, 32, 4), (64, 64, 64, 4), (128, 64, 32, 8), (64, 128, 32, 4))
    ]

# DOT_MODE: 0 = cast operands to fp32, exact products (interpreter / fallback); 1 = native half-type
# MMA with fp32 accumulation; 2 = fp32 via TF32; 3 = fp32 exact (IEEE).
@triton.jit
def _mma(a, b, DOT_MODE: tl.constexpr):
    if DOT_MODE == 0:
        return tl.dot(a.to(tl.float32), b.to(tl.float32), input_precision="ieee")
    elif DOT_MODE == 1:
        return tl.dot(a, b)
    elif DOT_MODE == 2:
        return tl.dot(a, b, input_precision="tf32")
    else:
        return tl.dot(a, b, input_precision="ieee")


@triton.autotune(configs=_configs_fwd(), key=["LOGN", "IN", "OUT", "V", "SPLITK", "B1", "DOT_MODE"])
@triton.jit
def masked_conv_fwd_kernel(
    x_ptr,
    w_ptr,
    table_ptr,
    rows_ptr,
    vk_ptr,
    vk_seg_ptr,
    out_ptr,
    N,
    IN,
    OUT,
    V,
    LOGN,
    SPLITK,
    B1: tl.constexpr,
    B2: tl.constexpr,
    BK: tl.constexpr,
    DOT_MODE: tl.constexpr,
):
    """fp32 out[split, rows, :] of one (B1 × B2) tile for one split of its (offset, channel-block) loop."""
    pid_m = tl.program_id(0)
    pid_n = tl.program_id(1)
    pid_k = tl.program_id(2)
    offs_m = pid_m * B1 + tl.arange(0, B1)
    m_mask = offs_m < N
    rows = tl.load(rows_ptr + offs_m, mask=m_mask, other=0).to(tl.int64)
    offs_n = pid_n * B2 + tl.arange(0, B2)
    n_mask = offs_n < OUT
    seg_lo = tl.load(vk_seg_ptr + pid_m)
    seg_hi = tl.load(vk_seg_ptr + pid_m + 1)
    n_cb = (IN + BK - 1) // BK
    total = (seg_hi - seg_lo) * n_cb
    per_split = (total + SPLITK - 1) // SPLITK
    it_lo = pid_k * per_split
    it_hi = tl.minimum(total, it_lo + per_split)
    acc = tl.full((B1, B2), 0.0, tl.float32)
    for it in range(it_lo, it_hi):
        j = it // n_cb
        cb = it - j * n_cb
        v = tl.load(vk_ptr + seg_lo + j)
        nbr = tl.load(table_ptr + rows * V + v, mask=m_mask, other=-1)
        offs_k = cb * BK + tl.arange(0, BK)
        k_mask = offs_k < IN
        a = tl.load(
            x_ptr + nbr.to(tl.int64)[:, None] * IN + offs_k[None, :],
            mask=(nbr >= 0)[:, None] & k_mask[None, :],
            other=0.0,
        )
        b = tl.load(
            w_ptr + (v * IN + offs_k).to(tl.int64)[:, None] * OUT + offs_n[None, :],
            mask=k_mask[:, None] & n_mask[None, :],
            other=0.0,
        )
        acc += _mma(a, b, DOT_MODE)
    dst = out_ptr + (pid_k * N + rows)[:, None] * OUT + offs_n[None, :]
    tl.store(dst, acc.to(out_ptr.dtype.element_ty), mask=m_mask[:, None] & n_mask[None, :])


@triton.autotune(configs=_configs_wgrad(), key=["LOGN", "IN", "OUT", "V", "SPLITK", "DOT_MODE"])
@triton.jit
def masked_conv_wgrad_kernel(
    x_ptr,
    g_ptr,
    in_rows_ptr,
    out_rows_ptr,
    seg_ptr,
    gw_ptr,
    IN,
    OUT,
    V,
    LOGN,
    SPLITK,
    B1: tl.constexpr,
    B2: tl.constexpr,
    BK: tl.constexpr,
    DOT_MODE: tl.constexpr,
):
    """gw[split, v, i-tile, o-tile] = Σ over a split of v's pairs of x[in]ᵀ · g[out] (fp32)."""
    v = tl.program_id(0)
    pid_t = tl.program_id(1)
    pid_k = tl.program_id(2)
    n_tiles_o = (OUT + B2 - 1) // B2
    ti = pid_t // n_tiles_o
    to = pid_t - ti * n_tiles_o
    offs_i = ti * B1 + tl.arange(0, B1)
    offs_o = to * B2 + tl.arange(0, B2)
    i_mask = offs_i < IN
    o_mask = offs_o < OUT
    p_lo = tl.load(seg_ptr + v)
    p_hi = tl.load(seg_ptr + v + 1)
    n_chunks = (p_hi - p_lo + BK - 1) // BK
    per_split = (n_chunks + SPLITK - 1) // SPLITK
    c_lo = pid_k * per_split
    c_hi = tl.minimum(n_chunks, c_lo + per_split)
    acc = tl.full((B1, B2), 0.0, tl.float32)
    for c in range(c_lo, c_hi):
        offs_p = p_lo + c * BK + tl.arange(0, BK)
        p_mask = offs_p < p_hi
        src = tl.load(in_rows_ptr + offs_p, mask=p_mask, other=0).to(tl.int64)
        dst = tl.load(out_rows_ptr + offs_p, mask=p_mask, other=0).to(tl.int64)
        xt = tl.load(x_ptr + src[None, :] * IN + offs_i[:, None], mask=i_mask[:, None] & p_mask[None, :], other=0.0)
        gt = tl.load(g_ptr + dst[:, None] * OUT + offs_o[None, :], mask=p_mask[:, None] & o_mask[None, :], other=0.0)
        acc += _mma(xt, gt, DOT_MODE)
    base = (pid_k * V + v).to(tl.int64) * IN * OUT
    tl.store(gw_ptr + base + offs_i[:, None] * OUT + offs_o[None, :], acc, mask=i_mask[:, None] & o_mask[None, :])
