"""Scaled dot-product attention backends, dense and packed variable-length.

Every backend is a stateless object registered by name in
:data:`trellis2.registry.ATTENTION_BACKENDS`; models take ``attn_backend: str`` and resolve it with
:func:`get_attention_backend` (unknown names raise with the list of known ones). A backend answers
three calls, all non-causal, without dropout, with the usual ``1/sqrt(head_dim)`` scale:

- :meth:`AttentionBackend.dense`: ``q`` [B, Lq, H, D], ``k``/``v`` [B, Lk, H, D] -> [B, Lq, H, D].
- :meth:`AttentionBackend.varlen`: a batch of token sets of different lengths packed along the first
  dimension (``q`` [Nq, H, D], ``k``/``v`` [Nk, H, D]) with their :class:`Segments` (``cu_seqlens``
  style); attention never crosses samples.
- :meth:`AttentionBackend.cross`: packed queries against dense per-sample keys/values
  ([B, Lk, H, D], e.g. image tokens).

Built-in backends:

- ``sdpa`` (default): :func:`torch.nn.functional.scaled_dot_product_attention`. Variable lengths are
  padded to the longest sample with a key-padding mask (no mask at all when every sample has the same
  length, so the fused kernels apply).
- ``reference``: plain ``softmax(q k^T / sqrt(d)) v`` in fp32, one sample at a time (for tests).
- ``flash_attn``: the ``flash_attn`` package's ``flash_attn_func`` / ``flash_attn_varlen_func``; registered
  only when the package imports (CUDA, fp16/bf16 inputs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Optional, Sequence

import torch
import torch.nn.functional as F

from trellis2.registry import ATTENTION_BACKENDS

try:  # optional third-party kernels
    import flash_attn as _flash_attn
except ImportError:  # pragma: no cover - depends on the environment
    _flash_attn = None

__all__ = [
    "Segments",
    "AttentionBackend",
    "SDPABackend",
    "ReferenceBackend",
    "get_attention_backend",
    "attention_backend_names",
]


@dataclass(frozen=True)
class Segments:
    """Lengths of the samples of a packed token batch.

    ``lengths`` is a host-side tuple (no device synchronisation is ever needed to read it); the
    device tensors are built on demand. Sample ``b`` owns rows ``offsets[b]:offsets[b+1]``.
    """

    lengths: tuple[int, ...]

    @staticmethod
    def from_lengths(lengths: Sequence[int]) -> "Segments":
        lengths = tuple(int(n) for n in lengths)
        if any(n < 0 for n in lengths):
            raise ValueError(f"segment lengths must be >= 0, got {lengths}")
        return Segments(lengths)

    @staticmethod
    def from_offsets(offsets: torch.Tensor) -> "Segments":
        """From (B + 1,) cumulative offsets (e.g. ``SparseTensor.offsets``)."""
        o = [int(v) for v in offsets.tolist()]
        return Segments.from_lengths([b - a for a, b in zip(o[:-1], o[1:])])

    @staticmethod
    def uniform(batch_size: int, length: int) -> "Segments":
        return Segments((int(length),) * int(batch_size))

    @property
    def batch_size(self) -> int:
        return len(self.lengths)

    @property
    def total(self) -> int:
        return sum(self.lengths)

    @property
    def max_len(self) -> int:
        return max(self.lengths, default=0)

    @property
    def is_uniform(self) -> bool:
        """All samples have the same length (a dense [B, L] batch)."""
        return len(set(self.lengths)) <= 1

    def offsets(self) -> list[int]:
        out = [0]
        for n in self.lengths:
            out.append(out[-1] + n)
        return out

    def cu_seqlens(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """(B + 1,) int32 cumulative lengths (flash-attn convention)."""
        return torch.tensor(self.offsets(), dtype=torch.int32, device=device)

    @cached_property
    def _rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """CPU (sample index, position in sample) of every packed row; a pure function of ``lengths``."""
        counts = torch.tensor(self.lengths, dtype=torch.int64)
        starts = torch.tensor(self.offsets()[:-1], dtype=torch.int64)
        index = torch.repeat_interleave(torch.arange(self.batch_size), counts)
        return index, torch.arange(self.total) - starts[index]

    def batch_index(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """(N,) int64 sample index of every packed row."""
        return self._rows[0].to(device)

    def position(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """(N,) int64 position of every packed row inside its sample."""
        return self._rows[1].to(device)


def _check_packed(name: str, x: torch.Tensor, seg: Segments) -> None:
    if x.dim() != 3:
        raise ValueError(f"{name} must be packed [N, H, D], got shape {tuple(x.shape)}")
    if x.shape[0] != seg.total:
        raise ValueError(f"{name} has {x.shape[0]} rows but its segments hold {seg.total} tokens")


class AttentionBackend:
    """Interface of an attention backend (see the module docstring)."""

    name: str = ""

    def dense(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def varlen(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_seg: Segments,
               kv_seg: Segments) -> torch.Tensor:
        raise NotImplementedError

    def cross(self, q: torch.Tensor, q_seg: Segments, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Packed queries ``q`` [Nq, H, D] against dense ``k``/``v`` [B, Lk, H, D]."""
        if k.dim() != 4 or k.shape != v.shape:
            raise ValueError(f"cross-attention keys/values must be dense [B, L, H, D], got {tuple(k.shape)}, "
                             f"{tuple(v.shape)}")
        if k.shape[0] != q_seg.batch_size:
            raise ValueError(f"{q_seg.batch_size} query samples but keys/values for {k.shape[0]}")
        B, L, H, D = k.shape
        return self.varlen(q, k.reshape(B * L, H, D), v.reshape(B * L, H, D), q_seg, Segments.uniform(B, L))

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def _pad(x: torch.Tensor, seg: Segments) -> torch.Tensor:
    """Packed [N, H, D] -> zero-padded [B, max_len, H, D]."""
    B, L = seg.batch_size, seg.max_len
    if seg.is_uniform:
        return x.reshape(B, L, *x.shape[1:])
    out = x.new_zeros(B, L, *x.shape[1:])
    out[seg.batch_index(x.device), seg.position(x.device)] = x
    return out


def _unpad(x: torch.Tensor, seg: Segments) -> torch.Tensor:
    """Padded [B, max_len, H, D] -> packed [N, H, D]."""
    if seg.is_uniform:
        return x.reshape(seg.total, *x.shape[2:])
    return x[seg.batch_index(x.device), seg.position(x.device)]


@ATTENTION_BACKENDS.register("sdpa")
class SDPABackend(AttentionBackend):
    """``torch.nn.functional.scaled_dot_product_attention``; varlen through padding + key mask."""

    name = "sdpa"

    def dense(self, q, k, v):
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        return out.transpose(1, 2)

    def varlen(self, q, k, v, q_seg, kv_seg):
        _check_packed("q", q, q_seg)
        _check_packed("k", k, kv_seg)
        _check_packed("v", v, kv_seg)
        if q_seg.batch_size != kv_seg.batch_size:
            raise ValueError(f"{q_seg.batch_size} query samples but {kv_seg.batch_size} key/value samples")
        if q_seg.total == 0:
            return q.new_zeros(q.shape[0], q.shape[1], v.shape[2])
        # Samples without queries take no part; drop them so no row attends to an empty key set.
        keep = [b for b, n in enumerate(q_seg.lengths) if n > 0]
        if len(keep) < q_seg.batch_size:
            if any(kv_seg.lengths[b] == 0 for b in keep):
                raise ValueError("a sample with queries has no keys")
            k_off = kv_seg.offsets()
            idx = torch.cat([torch.arange(k_off[b], k_off[b + 1]) for b in keep]).to(k.device)
            k, v = k[idx], v[idx]
            q_seg = Segments(tuple(q_seg.lengths[b] for b in keep))
            kv_seg = Segments(tuple(kv_seg.lengths[b] for b in keep))
        qp, kp, vp = _pad(q, q_seg), _pad(k, kv_seg), _pad(v, kv_seg)
        mask = None
        if not kv_seg.is_uniform:
            lk = torch.tensor(kv_seg.lengths, device=q.device)
            mask = (torch.arange(kv_seg.max_len, device=q.device)[None, :] < lk[:, None])[:, None, None, :]
        out = F.scaled_dot_product_attention(qp.transpose(1, 2), kp.transpose(1, 2), vp.transpose(1, 2),
                                             attn_mask=mask)
        return _unpad(out.transpose(1, 2), q_seg)

    def cross(self, q, q_seg, k, v):
        if k.dim() != 4 or k.shape != v.shape or k.shape[0] != q_seg.batch_size:
            return super().cross(q, q_seg, k, v)  # raises the shape error
        _check_packed("q", q, q_seg)
        out = F.scaled_dot_product_attention(_pad(q, q_seg).transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        return _unpad(out.transpose(1, 2), q_seg)


def _reference_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """[L, H, D] x [S, H, D] -> [L, H, D] in fp32."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = torch.einsum("lhd,shd->hls", q.float(), k.float()) * scale
    return torch.einsum("hls,shd->lhd", logits.softmax(dim=-1), v.float()).to(q.dtype)


@ATTENTION_BACKENDS.register("reference")
class ReferenceBackend(AttentionBackend):
    """Plain ``softmax(q k^T / sqrt(d)) v`` in fp32, one sample at a time."""

    name = "reference"

    def dense(self, q, k, v):
        return torch.stack([_reference_attention(q[b], k[b], v[b]) for b in range(q.shape[0])])

    def varlen(self, q, k, v, q_seg, kv_seg):
        _check_packed("q", q, q_seg)
        _check_packed("k", k, kv_seg)
        _check_packed("v", v, kv_seg)
        if q_seg.batch_size != kv_seg.batch_size:
            raise ValueError(f"{q_seg.batch_size} query samples but {kv_seg.batch_size} key/value samples")
        qo, ko = q_seg.offsets(), kv_seg.offsets()
        parts = []
        for b in range(q_seg.batch_size):
            if q_seg.lengths[b] == 0:
                continue
            if kv_seg.lengths[b] == 0:
                raise ValueError(f"sample {b} has queries but no keys")
            parts.append(_reference_attention(q[qo[b]:qo[b + 1]], k[ko[b]:ko[b + 1]], v[ko[b]:ko[b + 1]]))
        return torch.cat(parts) if parts else q.new_zeros(0, q.shape[1], v.shape[2])


if _flash_attn is not None:  # pragma: no cover - needs CUDA and the flash_attn package

    @ATTENTION_BACKENDS.register("flash_attn")
    class FlashAttnBackend(AttentionBackend):
        """The ``flash_attn`` kernels (CUDA; q/k/v in fp16 or bf16)."""

        name = "flash_attn"

        @staticmethod
        def _check(*xs: torch.Tensor) -> None:
            for x in xs:
                if x.dtype not in (torch.float16, torch.bfloat16):
                    raise TypeError(f"attention backend 'flash_attn' needs fp16/bf16 inputs, got {x.dtype} "
                                    "(run under autocast or pick attn_backend='sdpa')")

        def dense(self, q, k, v):
            self._check(q, k, v)
            return _flash_attn.flash_attn_func(q, k, v)

        def varlen(self, q, k, v, q_seg, kv_seg):
            self._check(q, k, v)
            _check_packed("q", q, q_seg)
            _check_packed("k", k, kv_seg)
            return _flash_attn.flash_attn_varlen_func(
                q, k, v, q_seg.cu_seqlens(q.device), kv_seg.cu_seqlens(q.device), q_seg.max_len, kv_seg.max_len)


def attention_backend_names() -> list[str]:
    """Names of the attention backends usable in this environment."""
    return ATTENTION_BACKENDS.names()


def get_attention_backend(name: str) -> AttentionBackend:
    """The backend registered as ``name``; unknown names raise ``UnknownPluginError`` listing the known."""
    if not isinstance(name, str):
        raise TypeError(f"attn_backend must be a backend name (str), got {type(name).__name__}")
    return ATTENTION_BACKENDS.get(name)()

