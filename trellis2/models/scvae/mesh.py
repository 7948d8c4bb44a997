"""From shape-decoder outputs to O-Voxels and meshes (bridge to :mod:`trellis2.ovoxel`).

Training (stage 2 render losses) extracts meshes in ``train`` mode: ground-truth flags decide the
topology, and the mesh is differentiable w.r.t. the predicted dual vertices and split weights
(weighted 5th vertex, 4 triangles per quad). Inference uses the predicted flags (``logits > 0``) and the
split-weight diagonal rule (2 triangles per quad).
"""

from __future__ import annotations

from typing import Optional

import torch

from ... import ovoxel
from ... import sparse as sp
from .decoder import ShapeHeads

__all__ = ["decoded_ovoxels", "ovoxel_meshes"]


def decoded_ovoxels(
    out: sp.SparseTensor,
    heads: ShapeHeads,
    resolution: int,
    flags: Optional[torch.Tensor] = None,
) -> list:
    """One :class:`~trellis2.ovoxel.OVoxel` per batch element of a shape-decoder output.

    Args:
        out: the decoder output (its coords give the voxels).
        heads: ``ShapeDecoder.heads(out)``.
        resolution: the grid size of the decoded voxels.
        flags: (N, 3) bool flags to use instead of the predicted ``flag_logits > 0`` (ground-truth
            topology for train-mode extraction).
    """
    if flags is None:
        flags = heads.flag_logits > 0
    if flags.shape != heads.flag_logits.shape:
        raise ValueError(f"flags must be {tuple(heads.flag_logits.shape)}, got {tuple(flags.shape)}")
    result = []
    for sl in out.layout:
        result.append(
            ovoxel.OVoxel(
                resolution=int(resolution),
                coords=out.coords[sl, 1:].to(torch.int32),
                dual_vertices=heads.vertices[sl],
                flags=flags[sl].bool(),
                split_weights=heads.split_weights[sl],
            )
        )
    return result


def ovoxel_meshes(ovoxels: list, train: bool = False) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``(vertices, faces)`` of each O-Voxel (differentiable in ``train`` mode)."""
    return [ovoxel.ovoxel_to_mesh(ov, split_weights=ov.split_weights, train=train) for ov in ovoxels]
