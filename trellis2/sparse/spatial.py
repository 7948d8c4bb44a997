"""×2 space⇄channel reshuffles and the SC-VAE residual shortcuts.

``space_to_channel(x)`` (fine → coarse): voxel ``(b, x, y, z)`` becomes child
``k = x%2 + 2·(y%2) + 4·(z%2)`` of parent ``(b, x//2, y//2, z//2)``; the parent's features are the
eight children's features packed **child-major** — channels ``[k·C, (k+1)·C)`` hold child ``k`` — with
zeros for missing children. Coarse coords are sorted by ``(b, x, y, z)``. The coarse structure is
``x.structure.coarsen()`` (the same object for every tensor on one fine structure while it is alive) and carries the relation as
``coarse.subdivision``; ``coarse.subdivision.child_mask`` is the child occupancy (the subdivision
ground truth).

``channel_to_space(x, child_mask=... | fine=...)`` (coarse → fine) is the inverse: features
(M, 8·C) are split child-major into (M·8, C) and the selected children become fine voxels.
- ``fine=`` a fine :class:`SparseStructure`: the result lives on exactly that structure (its rows,
  its order) — e.g. ``fine = x.structure.subdivision.fine`` gives back the original fine tensor of
  a ``space_to_channel`` exactly. The relation is taken from ``x.structure.subdivision`` or
  ``fine.parent_subdivision`` when they link the two structures, else computed (every fine voxel's
  parent must be present in ``x``).
- ``child_mask=`` (M, 8) bool: fine voxels are ``2·parent + bits(k)``, ordered parent-major then by
  ascending ``k``, on the structure ``x.structure.refine(child_mask).fine``. Pass a
  :class:`Subdivision` (from ``x.structure.refine(mask)``) instead of the mask to put several
  tensors on one shared fine structure.

Residual shortcuts of the SC-VAE down/up blocks (official ``avg_groups`` = 4 / ``dup_groups`` = 4):
``avg_groups(x, out_channels)`` averages each run of ``C / out_channels`` consecutive channels;
``dup_groups(x, out_channels)`` repeats every channel ``out_channels / C`` times
(``repeat_interleave``). Applied after ``space_to_channel`` the averaged runs stay inside one child
(empty children count as zeros); applied after ``channel_to_space`` child ``k``'s skip is its slice of
the parent's channels, each repeated.
"""

from __future__ import annotations

from typing import Optional, Union

import torch

from .structure import SparseStructure, Subdivision
from .tensor import SparseTensor
from .neighbor import voxel_keys

__all__ = ["space_to_channel", "channel_to_space", "avg_groups", "dup_groups", "subdivision_between"]


def space_to_channel(x: SparseTensor) -> SparseTensor:
    """×2 fine → coarse: (N, C) → (M, 8·C), child-major, missing children zero."""
    coarse = x.structure.coarsen()
    sub = coarse.subdivision
    feats = x.feats
    rest = feats.shape[1:]
    grid = feats.new_zeros(coarse.num_voxels * 8, *rest)
    grid = grid.index_copy(0, sub.slot, feats)  # out-of-place: differentiable w.r.t. feats
    return SparseTensor(grid.reshape(coarse.num_voxels, 8 * rest[0], *rest[1:]), structure=coarse)


def subdivision_between(coarse: SparseStructure, fine: SparseStructure) -> Subdivision:
    """The ×2 relation between two structures: reuses the links they carry, else computes it.

    Raises ``ValueError`` if some fine voxel has no parent in ``coarse``.
    """
    sub = coarse.subdivision
    if sub is not None and (sub.fine is fine or sub.fine.same_as(fine)):
        return sub if sub.fine is fine else Subdivision(coarse, fine, sub.parent, sub.child)
    sub = fine.parent_subdivision
    if sub is not None and (sub.coarse is coarse or sub.coarse.same_as(coarse)):
        return sub if sub.fine is fine else Subdivision(coarse, fine, sub.parent, sub.child)
    if fine.batch_size != coarse.batch_size:
        raise ValueError(f"batch sizes differ: coarse {coarse.batch_size}, fine {fine.batch_size}")
    # general case: look up every fine voxel's parent among the coarse coords
    fc = fine.coords.to(torch.int64)
    half = torch.div(fc[:, 1:], 2, rounding_mode="floor")
    child = ((fc[:, 1:] - 2 * half) * torch.tensor([1, 2, 4], device=fc.device)).sum(dim=1)
    both = torch.cat([coarse.coords.to(torch.int64), torch.cat([fc[:, :1], half], dim=1)], dim=0)
    keys, _ = voxel_keys(both, 0)
    ckeys, qkeys = keys[: coarse.num_voxels], keys[coarse.num_voxels :]
    sorted_keys, order = torch.sort(ckeys)
    if coarse.num_voxels == 0:
        if fine.num_voxels:
            raise ValueError("fine structure has voxels but the coarse one is empty")
        return Subdivision(coarse, fine, child.new_zeros(0), child)
    pos = torch.searchsorted(sorted_keys, qkeys).clamp_(max=coarse.num_voxels - 1)
    found = sorted_keys[pos] == qkeys
    if not bool(found.all()):
        raise ValueError(f"{int((~found).sum())} fine voxels have no parent voxel in the coarse structure")
    parent = order[pos]
    if torch.unique(parent * 8 + child).numel() != fine.num_voxels:
        raise ValueError("fine structure contains duplicate voxels")
    return Subdivision(coarse, fine, parent, child)


def channel_to_space(
    x: SparseTensor,
    child_mask: Optional[Union[torch.Tensor, Subdivision]] = None,
    *,
    fine: Optional[SparseStructure] = None,
) -> SparseTensor:
    """×2 coarse → fine: (M, 8·C) → (N_fine, C). Give exactly one of ``child_mask`` or ``fine``."""
    if (child_mask is None) == (fine is None):
        raise ValueError(
            "channel_to_space needs exactly one of child_mask (an (M, 8) bool mask or a Subdivision from "
            "x.structure.refine(mask)) or fine (the fine SparseStructure, e.g. x.structure.subdivision.fine)"
        )
    feats = x.feats
    if feats.dim() < 2 or feats.shape[1] % 8:
        raise ValueError(f"channel_to_space needs a channel count divisible by 8, got feats {tuple(feats.shape)}")
    if fine is not None:
        sub = subdivision_between(x.structure, fine)
    elif isinstance(child_mask, Subdivision):
        sub = child_mask
        if not (sub.coarse is x.structure or sub.coarse.same_as(x.structure)):
            raise ValueError("the Subdivision given as child_mask was refined from a different structure")
    else:
        sub = x.structure.refine(child_mask)
    m = x.num_voxels
    grid = feats.reshape(m * 8, feats.shape[1] // 8, *feats.shape[2:])
    return SparseTensor(grid.index_select(0, sub.slot), structure=sub.fine)


def _feats_of(x: Union[SparseTensor, torch.Tensor]) -> torch.Tensor:
    return x.feats if isinstance(x, SparseTensor) else x


def avg_groups(x: Union[SparseTensor, torch.Tensor], out_channels: int):
    """Average each run of ``C // out_channels`` consecutive channels: (N, C) → (N, out_channels)."""
    f = _feats_of(x)
    c = f.shape[1]
    if out_channels <= 0 or c % out_channels:
        raise ValueError(f"avg_groups: {c} channels are not divisible into {out_channels} groups")
    out = f.reshape(f.shape[0], out_channels, c // out_channels, *f.shape[2:]).mean(dim=2)
    return x.replace(out) if isinstance(x, SparseTensor) else out


def dup_groups(x: Union[SparseTensor, torch.Tensor], out_channels: int):
    """Repeat every channel ``out_channels // C`` times, adjacently: (N, C) → (N, out_channels)."""
    f = _feats_of(x)
    c = f.shape[1]
    if c <= 0 or out_channels % c:
        raise ValueError(f"dup_groups: {out_channels} output channels are not a multiple of {c}")
    out = f.repeat_interleave(out_channels // c, dim=1)
    return x.replace(out) if isinstance(x, SparseTensor) else out
