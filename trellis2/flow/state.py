"""How the flow code handles one kind of state ``x``: a dense tensor or a sparse voxel tensor.

The path, the training loss and the samplers only use elementwise arithmetic (``+ − ·`` with numbers
and states of the same layout) plus the handful of per-sample operations of :class:`StateOps`. Dense
tensors ((B, ...) with the batch first) and :class:`~trellis2.sparse.SparseTensor` are built in
(:func:`ops_for` picks by type); another state type plugs in by passing its own :class:`StateOps`
subclass as ``ops=`` to the samplers.
"""

from __future__ import annotations

from typing import Any, Optional

import torch

from trellis2.sparse import SparseTensor, sparse_cat

__all__ = ["StateOps", "DenseOps", "SparseOps", "DENSE_OPS", "SPARSE_OPS", "ops_for"]


class StateOps:
    """Per-sample operations on a batched state (the interface; see :class:`DenseOps`)."""

    def batch_size(self, x: Any) -> int:
        raise NotImplementedError

    def device(self, x: Any) -> torch.device:
        raise NotImplementedError

    def per_sample(self, values: torch.Tensor, like: Any) -> Any:
        """(B,) values as an operand that multiplies sample ``b`` of ``like`` by ``values[b]``."""
        raise NotImplementedError

    def randn_like(self, x: Any, generator: Optional[torch.Generator] = None) -> Any:
        """Standard normal noise with the layout of ``x``."""
        raise NotImplementedError

    def duplicate(self, x: Any) -> Any:
        """``x`` followed by a copy of itself along the batch (2B samples): batched CFG."""
        raise NotImplementedError

    def halves(self, out: Any, like: Any) -> tuple[Any, Any]:
        """Split a 2B-sample model output (input :meth:`duplicate` of ``like``) into two B-sample states."""
        raise NotImplementedError

    def repeat(self, x: Any, n: int) -> Any:
        """``n`` copies of ``x`` one after the other along the batch (n·B samples): one forward for ``n``
        conditions (multi-image ``multidiffusion``)."""
        raise NotImplementedError

    def chunks(self, out: Any, like: Any, n: int) -> list[Any]:
        """Split an n·B-sample model output (input :meth:`repeat` of ``like``) into ``n`` B-sample states."""
        raise NotImplementedError

    def per_sample_std(self, x: Any) -> torch.Tensor:
        """(B,) std over all entries of each sample (the CFG-rescale statistic)."""
        raise NotImplementedError

    def mse(self, pred: Any, target: Any) -> torch.Tensor:
        """Scalar fp32 mean squared error over all entries of the batch."""
        raise NotImplementedError

    def per_sample_mse(self, pred: Any, target: Any) -> torch.Tensor:
        """(B,) fp32 mean squared error of each sample."""
        raise NotImplementedError


class DenseOps(StateOps):
    """(B, ...) tensors. The CFG-rescale std is unbiased (``torch.std``), as the official dense sampler."""

    def batch_size(self, x: torch.Tensor) -> int:
        return x.shape[0]

    def device(self, x: torch.Tensor) -> torch.device:
        return x.device

    def per_sample(self, values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        if values.shape != (like.shape[0],):
            raise ValueError(f"per-sample values of shape {tuple(values.shape)} for a batch of {like.shape[0]}")
        return values.to(like.dtype).reshape(-1, *([1] * (like.dim() - 1)))

    def randn_like(self, x: torch.Tensor, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        return _randn(x.shape, x, generator)

    def duplicate(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, x], 0)

    def halves(self, out: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = like.shape[0]
        if out.shape[0] != 2 * b:
            raise ValueError(f"batched model output has {out.shape[0]} samples, expected {2 * b}")
        return out[:b], out[b:]

    def repeat(self, x: torch.Tensor, n: int) -> torch.Tensor:
        return torch.cat([x] * int(n), 0)

    def chunks(self, out: torch.Tensor, like: torch.Tensor, n: int) -> list[torch.Tensor]:
        b = like.shape[0]
        if out.shape[0] != n * b:
            raise ValueError(f"batched model output has {out.shape[0]} samples, expected {n * b}")
        return list(out.split(b, 0))

    def per_sample_std(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(x.shape[0], -1).std(dim=1)

    def mse(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return (pred.float() - target.float()).square().mean()

    def per_sample_mse(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return (pred.float() - target.float()).square().reshape(pred.shape[0], -1).mean(dim=1)


class SparseOps(StateOps):
    """:class:`~trellis2.sparse.SparseTensor` states. Losses average over all token × channel entries
    (larger objects weigh more, as the official sparse trainers); the CFG-rescale std is the population
    std over each sample's tokens and channels, as the official sparse sampler."""

    def batch_size(self, x: SparseTensor) -> int:
        return x.batch_size

    def device(self, x: SparseTensor) -> torch.device:
        return x.device

    def per_sample(self, values: torch.Tensor, like: SparseTensor) -> torch.Tensor:
        if values.shape != (like.batch_size,):
            raise ValueError(f"per-sample values of shape {tuple(values.shape)} for a batch of {like.batch_size}")
        return values.to(like.dtype).reshape(-1, *([1] * (like.feats.dim() - 1)))

    def randn_like(self, x: SparseTensor, generator: Optional[torch.Generator] = None) -> SparseTensor:
        return x.replace(_randn(x.feats.shape, x.feats, generator))

    def duplicate(self, x: SparseTensor) -> SparseTensor:
        # the doubled structure is a function of the coords: built once per structure, so every step of a
        # trajectory (and every input on the same voxels) shares it, with the maps a model builds on it
        doubled = x.structure.memoize("flow.batch_doubled", _doubled_structure)
        return SparseTensor(torch.cat([x.feats, x.feats], 0), structure=doubled)

    def halves(self, out: SparseTensor, like: SparseTensor) -> tuple[SparseTensor, SparseTensor]:
        n = like.num_voxels
        if out.num_voxels != 2 * n:
            raise ValueError(f"batched model output has {out.num_voxels} voxels, expected {2 * n}")
        return like.replace(out.feats[:n]), like.replace(out.feats[n:])

    def repeat(self, x: SparseTensor, n: int) -> SparseTensor:
        # as duplicate: one n-fold structure per structure, shared by every step and input on those voxels
        n = int(n)
        repeated = x.structure.memoize(("flow.batch_repeated", n), lambda s: _repeated_structure(s, n))
        return SparseTensor(torch.cat([x.feats] * n, 0), structure=repeated)

    def chunks(self, out: SparseTensor, like: SparseTensor, n: int) -> list[SparseTensor]:
        m = like.num_voxels
        if out.num_voxels != n * m:
            raise ValueError(f"batched model output has {out.num_voxels} voxels, expected {n * m}")
        return [like.replace(f) for f in out.feats.split(m, 0)]

    def _per_sample_sums(self, x: SparseTensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) sums of the per-row ``values`` and (B,) entry counts (rows × channels)."""
        flat = values.reshape(values.shape[0], -1)
        sums = flat.new_zeros(x.batch_size).index_add_(0, x.batch_index, flat.sum(dim=1))
        counts = x.structure.counts.to(device=flat.device, dtype=flat.dtype) * flat.shape[1]
        return sums, counts.clamp_min(1)

    def per_sample_std(self, x: SparseTensor) -> torch.Tensor:
        f = x.feats.float()
        sums, counts = self._per_sample_sums(x, f)
        mean = sums / counts
        sq, _ = self._per_sample_sums(x, (f - mean.index_select(0, x.batch_index).unsqueeze(1)).square())
        return (sq / counts).sqrt().to(x.dtype)

    def mse(self, pred: SparseTensor, target: SparseTensor) -> torch.Tensor:
        return (pred.feats.float() - target.feats.float()).square().mean()

    def per_sample_mse(self, pred: SparseTensor, target: SparseTensor) -> torch.Tensor:
        sums, counts = self._per_sample_sums(target, (pred.feats.float() - target.feats.float()).square())
        return sums / counts


def _doubled_structure(structure):
    return _repeated_structure(structure, 2)


def _repeated_structure(structure, n: int):
    empty = SparseTensor(torch.zeros(structure.num_voxels, 0, device=structure.device), structure=structure)
    return sparse_cat([empty] * n, dim=0).structure


def _randn(shape, like: torch.Tensor, generator: Optional[torch.Generator]) -> torch.Tensor:
    if generator is None or generator.device == like.device:
        return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)
    return torch.randn(shape, generator=generator, device=generator.device, dtype=like.dtype).to(like.device)


DENSE_OPS = DenseOps()
SPARSE_OPS = SparseOps()


def ops_for(x: Any) -> StateOps:
    """The built-in :class:`StateOps` for ``x`` (a dense tensor or a SparseTensor)."""
    if isinstance(x, SparseTensor):
        return SPARSE_OPS
    if isinstance(x, torch.Tensor):
        return DENSE_OPS
    raise TypeError(
        f"no built-in flow state operations for {type(x).__name__}; pass ops=<a trellis2.flow.StateOps> "
        "for custom state types"
    )
