"""Triton submanifold convolution: masked implicit GEMM with split-K (the FlexGEMM idea).

Forward (and ``grad_in``, which is the same GEMM on ``grad_out`` with the flipped, transposed kernel):
voxels are sorted by neighbour mask (Gray-code order); each program owns ``B1`` sorted rows × ``B2``
output channels and loops only over the kernel offsets present in its block (the union of the
block's masks), gathering a ``B1 × BK`` input tile per step (zeros for missing neighbours) and
multiplying it with a ``BK × B2`` weight tile on the tensor cores. Split-K spreads a tile's
(offset, channel-block) iterations over a third grid axis writing an fp32 ``[SPLITK, N, Co]`` buffer
that is summed afterwards — no atomics, so results are deterministic. ``grad_W`` is a per-offset GEMM
``x[in]ᵀ · grad_out[out]`` over the pair lists of each offset, also split-K into an fp32 buffer.

Block sizes ``B2``/``BK`` (and ``B1``/``B2``/``BK`` of the weight gradient) are autotuned on the GPU;
``B1`` of the forward fixes the plan (the per-block offset unions) and is chosen by size. In Triton's
interpreter (CPU, for CI) a single small config runs and operands of ``tl.dot`` are cast to fp32,
which is exact and sidesteps the interpreter's bf16 ``tl.dot`` bug.

Compiled or interpreted is an explicit choice: ``TritonBackend(interpret=None)`` runs CUDA tensors
compiled and CPU tensors in the interpreter; ``interpret=True`` / ``False`` forces one mode. The kernel
file is built only for the modes used, by setting Triton's ``runtime.interpret`` knob for the time it is
executed (the process environment is not touched). fp64 is not supported (use the ``torch`` backend).
"""

from __future__ import annotations

import importlib.util
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch

from ...registry import SPARSE_CONV_BACKENDS
from ..neighbor import NeighborMap
from .base import SparseConvBackend
from .torch_backend import _check_args, _to_vio

__all__ = ["TritonBackend", "TritonPlan", "build_triton_plan", "triton_available", "kernel_module"]

_KERNEL_FILE = Path(__file__).with_name("_triton_kernels.py")
_kernel_modules: dict[bool, object] = {}
_kernel_lock = threading.Lock()
_HALF_TYPES = (torch.float16, torch.bfloat16)


def triton_available() -> bool:
    """True when ``triton`` can be imported."""
    return importlib.util.find_spec("triton") is not None


def kernel_module(interpret: bool):
    """The kernel module built for the GPU (``interpret=False``) or for Triton's interpreter, made once
    per mode on first use: ``triton.jit`` decides between the two when the file is executed, from the
    ``runtime.interpret`` knob, which is set for exactly that time."""
    with _kernel_lock:
        mod = _kernel_modules.get(interpret)
        if mod is None:
            if not triton_available():
                raise RuntimeError("the 'triton' sparse-conv backend needs the triton package (pip install triton)")
            import triton

            with triton.knobs.runtime.scope():
                triton.knobs.runtime.interpret = bool(interpret)
                name = f"{__package__}._triton_kernels_{'interpreter' if interpret else 'gpu'}"
                spec = importlib.util.spec_from_file_location(name, _KERNEL_FILE)
                mod = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(mod)
            _kernel_modules[interpret] = mod
        return mod


# --- plan --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TritonPlan:
    """Rows sorted by neighbour mask and, per block of ``block_rows`` sorted rows, the union offsets.

    Attributes:
        rows: (N,) int32 sorted rows. vk: int32 offsets, block after block. vk_seg: (nblocks + 1,) int32.
        block_rows, num_blocks, padded_pairs (Σ block rows × |union|).
    """

    rows: torch.Tensor
    vk: torch.Tensor
    vk_seg: torch.Tensor
    block_rows: int
    num_blocks: int
    padded_pairs: int
    num_voxels: int


def build_triton_plan(nmap: NeighborMap, block_rows: int) -> TritonPlan:
    """Sort by Gray-decoded neighbour mask and take the per-block union of present offsets (any device)."""
    table = nmap.table
    n, v = table.shape
    device = table.device
    present = table >= 0
    if v <= 63:
        weights = torch.tensor([1 << i for i in range(v)], dtype=torch.int64, device=device)
        masks = (present.to(torch.int64) * weights).sum(dim=1)
        shift = 1
        while shift < 64:
            masks = masks ^ (masks >> shift)
            shift <<= 1
        order = torch.sort(masks, stable=True).indices
    else:  # masks do not fit in int64: keep the row order
        order = torch.arange(n, device=device)
    nb = max(1, -(-n // block_rows))
    pad = nb * block_rows - n
    sorted_present = present.index_select(0, order)
    if pad:
        sorted_present = torch.cat([sorted_present, sorted_present.new_zeros(pad, v)])
    union = sorted_present.view(nb, block_rows, v).any(dim=1)  # (nb, V)
    blk, off = union.nonzero(as_tuple=True)  # block-major, offsets ascending
    counts = torch.bincount(blk, minlength=nb)
    seg = torch.zeros(nb + 1, dtype=torch.int64, device=device)
    torch.cumsum(counts, 0, out=seg[1:])
    rows_in_block = torch.full((nb,), block_rows, dtype=torch.int64, device=device)
    rows_in_block[-1] = block_rows - pad
    return TritonPlan(
        rows=order.to(torch.int32),
        vk=off.to(torch.int32),
        vk_seg=seg.to(torch.int32),
        block_rows=block_rows,
        num_blocks=nb,
        padded_pairs=int((counts * rows_in_block).sum()),
        num_voxels=n,
    )


def _pairs_int32(nmap: NeighborMap):
    def compute(m: NeighborMap):
        p = m.pair_lists()
        seg = torch.tensor(p.seg, dtype=torch.int32, device=m.device)
        return p.in_rows.to(torch.int32), p.out_rows.to(torch.int32), seg, max(
            (p.seg[i + 1] - p.seg[i] for i in range(m.volume)), default=0
        )

    return nmap.derived("triton_pairs_int32", compute)


# --- launches ----------------------------------------------------------------------------------------


def _sm_count(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).multi_processor_count
    return 1


def _pow2_floor(x: float) -> int:
    return 1 << max(0, int(math.floor(math.log2(max(1.0, x)))))


class _Launcher:
    def __init__(self, backend: "TritonBackend", device: torch.device, dtype: torch.dtype):
        self.interpret = device.type != "cuda" if backend.interpret is None else bool(backend.interpret)
        if device.type != "cuda" and not self.interpret:
            raise RuntimeError(
                "the 'triton' backend compiles kernels for CUDA tensors only; CPU tensors need "
                "TritonBackend(interpret=True) (Triton's interpreter, slow: tests) or the 'torch' backend"
            )
        if dtype == torch.float64:
            raise TypeError("the 'triton' backend does not support float64; use the 'torch' backend")
        self.k = kernel_module(self.interpret)
        self.backend = backend
        self.device = device
        if self.interpret:
            self.dot_mode = 0
        elif dtype in _HALF_TYPES:
            self.dot_mode = 1
        else:
            self.dot_mode = 2 if backend.allow_tf32 else 3

    def block_rows(self, n: int) -> int:
        if self.backend.block_rows is not None:
            return self.backend.block_rows
        if self.interpret:
            return 64
        return 128 if n >= (1 << 17) else 64

    def plan(self, nmap: NeighborMap) -> TritonPlan:
        b1 = self.block_rows(nmap.num_voxels)
        return nmap.derived(("triton_plan", b1), lambda m: build_triton_plan(m, b1))

    def fwd_splitk(self, plan: TritonPlan, out_ch: int, in_ch: int) -> int:
        if self.backend.splitk is not None:
            return self.backend.splitk
        if self.interpret:
            return 1
        tiles = plan.num_blocks * -(-out_ch // 64)
        # (offset, 32-channel block) iterations of one tile; keep >= 4 per split
        iters = plan.padded_pairs / max(1, plan.num_voxels) * -(-in_ch // 32)
        split = _pow2_floor(2 * _sm_count(self.device) / max(1, tiles))
        return int(max(1, min(split, 16, _pow2_floor(iters / 4))))

    def conv(self, x: torch.Tensor, w_vio: torch.Tensor, nmap: NeighborMap, plan: TritonPlan) -> torch.Tensor:
        """``x`` (N, IN), ``w_vio`` (V, IN, OUT) → (N, OUT) fp32 (not yet cast, no bias)."""
        n, in_ch = x.shape
        out_ch = w_vio.shape[2]
        split = self.fwd_splitk(plan, out_ch, in_ch)
        buf = torch.empty(split, n, out_ch, dtype=torch.float32, device=x.device)
        grid = lambda meta: (plan.num_blocks, triton_cdiv(out_ch, meta["B2"]), split)  # noqa: E731
        self.k.masked_conv_fwd_kernel[grid](
            x,
            w_vio,
            nmap.table,
            plan.rows,
            plan.vk,
            plan.vk_seg,
            buf,
            n,
            in_ch,
            out_ch,
            nmap.volume,
            int(math.log2(max(1, n))),
            SPLITK=split,
            B1=plan.block_rows,
            DOT_MODE=self.dot_mode,
        )
        return buf[0] if split == 1 else buf.sum(dim=0)

    def wgrad(self, x: torch.Tensor, g: torch.Tensor, nmap: NeighborMap) -> torch.Tensor:
        """(V, IN, OUT) fp32 ``Σ x[in]ᵀ g[out]`` per offset."""
        in_ch, out_ch = x.shape[1], g.shape[1]
        v = nmap.volume
        in_rows, out_rows, seg, max_pairs = _pairs_int32(nmap)
        if self.backend.splitk is not None:
            split = self.backend.splitk
        elif self.interpret:
            split = 1
        else:
            tiles = v * -(-in_ch // 64) * -(-out_ch // 64)
            split = int(max(1, min(64, _pow2_floor(4 * _sm_count(self.device) / tiles), _pow2_floor(max_pairs / 256))))
        buf = torch.empty(split, v, in_ch, out_ch, dtype=torch.float32, device=x.device)
        grid = lambda meta: (v, triton_cdiv(in_ch, meta["B1"]) * triton_cdiv(out_ch, meta["B2"]), split)  # noqa: E731
        self.k.masked_conv_wgrad_kernel[grid](
            x,
            g,
            in_rows,
            out_rows,
            seg,
            buf,
            in_ch,
            out_ch,
            v,
            int(math.log2(max(1, nmap.num_voxels))),
            SPLITK=split,
            DOT_MODE=self.dot_mode,
        )
        return buf[0] if split == 1 else buf.sum(dim=0)


def triton_cdiv(a: int, b: int) -> int:
    return -(-a // b)


class _TritonSubMConv3d(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, bias, nmap, backend):
        launcher = _Launcher(backend, feats.device, feats.dtype)
        n = feats.shape[0]
        co = weight.shape[0]
        ctx.save_for_backward(feats, weight)
        ctx.nmap, ctx.backend = nmap, backend
        ctx.bias_dtype = None if bias is None else bias.dtype
        if n == 0:
            return feats.new_zeros(0, co)
        w = _to_vio(weight.to(feats.dtype))
        out = launcher.conv(feats, w, nmap, launcher.plan(nmap))
        if bias is not None:
            out = out + bias.to(torch.float32)
        return out.to(feats.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        nmap = ctx.nmap
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        gx = gw = gb = None
        grad_out = grad_out.contiguous().to(feats.dtype)
        if feats.shape[0] == 0:
            gx = torch.zeros_like(feats) if need_x else None
            gw = torch.zeros_like(weight) if need_w else None
            gb = torch.zeros(weight.shape[0], dtype=ctx.bias_dtype, device=feats.device) if (need_b and ctx.bias_dtype) else None
            return gx, gw, gb, None, None
        launcher = _Launcher(ctx.backend, feats.device, feats.dtype)
        if need_x:
            w = _to_vio(weight.to(feats.dtype))
            w_back = w.flip(0).transpose(1, 2).contiguous()  # W'_v = W_{V-1-v}ᵀ
            gx = launcher.conv(grad_out, w_back, nmap, launcher.plan(nmap)).to(feats.dtype)
        if need_w:
            g = launcher.wgrad(feats, grad_out, nmap)  # (V, Ci, Co)
            gw = g.permute(2, 0, 1).reshape(weight.shape).to(weight.dtype)
        if need_b and ctx.bias_dtype is not None:
            gb = grad_out.sum(dim=0, dtype=torch.float32).to(ctx.bias_dtype)
        return gx, gw, gb, None, None


@SPARSE_CONV_BACKENDS.register("triton")
class TritonBackend(SparseConvBackend):
    """Triton masked implicit GEMM (see module docstring).

    Args:
        block_rows: rows per block (B1) of the forward / grad-input plan; default by size (64 or 128;
            32 in the interpreter).
        splitk: fixed split-K factor for all kernels; default chosen from the SM count (1 in the
            interpreter).
        allow_tf32: use TF32 tensor cores for fp32 inputs (faster, ~1e-3 relative error).
        interpret: ``None`` (default): compiled kernels for CUDA tensors, Triton's interpreter for CPU
            tensors; ``True``/``False`` force the interpreter / compiled kernels.
    """

    name = "triton"

    def __init__(self, block_rows: Optional[int] = None, splitk: Optional[int] = None, allow_tf32: bool = False,
                 interpret: Optional[bool] = None):
        if block_rows is not None and (block_rows < 16 or block_rows & (block_rows - 1)):
            raise ValueError(f"block_rows must be a power of two >= 16, got {block_rows}")
        if splitk is not None and splitk < 1:
            raise ValueError(f"splitk must be >= 1, got {splitk}")
        self.block_rows = block_rows
        self.splitk = splitk
        self.allow_tf32 = allow_tf32
        self.interpret = interpret

    def submanifold_conv3d(self, feats, weight, bias, neighbor_map):
        _check_args(feats, weight, bias, neighbor_map)
        return _TritonSubMConv3d.apply(feats.contiguous(), weight, bias, neighbor_map, self)
