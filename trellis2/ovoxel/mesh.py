"""O-Voxel → triangle mesh (flexible dual grid extraction)."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from . import _mesh_kernels as MK
from ._parallel import threads_for
from .errors import FaceIndexError, InvalidOVoxelError
from .structure import OVoxel, linear_keys

__all__ = ["ovoxel_to_mesh", "quad_indices", "orient_faces"]

_QUAD_SLOTS = torch.from_numpy(MK.QUAD_SLOTS)
_OFFSETS = torch.from_numpy(MK.NEIGHBOUR_OFFSETS)
# slots each flag axis needs
_NEEDS = torch.zeros(3, 6, dtype=torch.bool)
for _a in range(3):
    for _s in MK.QUAD_SLOTS[_a]:
        if _s >= 0:
            _NEEDS[_a, _s] = True

_SPLIT_02 = torch.tensor([[0, 1, 2], [0, 2, 3]])
_SPLIT_13 = torch.tensor([[0, 1, 3], [3, 1, 2]])
_SPLIT_TRAIN = torch.tensor([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])


def _sorted_keys_numpy(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted keys, permutation). Packs (key, index) into one int64 when it fits: np.sort is several
    times faster than np.argsort."""
    n = keys.shape[0]
    idx_bits = max(1, int(n - 1).bit_length())
    key_bits = max(1, int(keys.max()).bit_length()) if n else 1
    if key_bits + idx_bits <= 63:
        packed = np.sort((keys << idx_bits) | np.arange(n, dtype=np.int64))
        return packed >> idx_bits, packed & ((1 << idx_bits) - 1)
    perm = np.argsort(keys, kind="stable")
    return keys[perm], perm


def _neighbours_torch(coords: torch.Tensor, need: torch.Tensor, res: int) -> torch.Tensor:
    """Device-agnostic neighbour lookup: sorted keys + searchsorted (used for CUDA tensors)."""
    n = coords.shape[0]
    keys = linear_keys(coords, res)
    sk, perm = torch.sort(keys)
    out = torch.full((n, 6), -1, dtype=torch.int64, device=coords.device)
    c = coords.to(torch.int64)
    for s in range(6):
        off = _OFFSETS[s].to(coords.device)
        sel = need[:, s] & ((c + off) < res).all(dim=1)
        q = keys[sel] + int((off[0] * res + off[1]) * res + off[2])
        pos = torch.searchsorted(sk, q).clamp_(max=max(n - 1, 0))
        found = sk[pos] == q
        vals = torch.where(found, perm[pos], torch.full_like(pos, -1))
        out[sel, s] = vals
    return out


def _check_decodable(ov: OVoxel) -> None:
    """Cheap checks that keep the Numba kernels in bounds (full checks: ``OVoxel.validate``)."""
    n = ov.coords.shape[0] if ov.coords.ndim == 2 else -1
    for name, t in (("coords", ov.coords), ("dual_vertices", ov.dual_vertices), ("flags", ov.flags)):
        if t.ndim != 2 or t.shape != (n, 3):
            raise InvalidOVoxelError(f"invalid OVoxel: {name} must have shape (N, 3) with N = {n}, "
                                     f"got {tuple(t.shape)}")
    if ov.coords.dtype not in (torch.int32, torch.int64) or ov.flags.dtype != torch.bool:
        raise InvalidOVoxelError(f"invalid OVoxel: coords must be int32 and flags bool, got {ov.coords.dtype}, "
                                 f"{ov.flags.dtype}")
    if not ov.dual_vertices.is_floating_point():
        raise InvalidOVoxelError(f"invalid OVoxel: dual_vertices must be floating point, got "
                                 f"{ov.dual_vertices.dtype}")
    if n > 0:
        lo, hi = int(ov.coords.min()), int(ov.coords.max())
        if lo < 0 or hi >= ov.resolution:
            raise InvalidOVoxelError(f"invalid OVoxel: coords must lie in [0, {ov.resolution}), got [{lo}, {hi}]")


def quad_indices(ov: OVoxel) -> torch.Tensor:
    """(L, 4) int64 voxel indices of the quads: one per flagged edge whose 4 voxels all exist, each in the
    official vertex order, ordered by (voxel key ``x·R²+y·R+z``, axis) whatever the voxel order."""
    if ov.coords.device.type == "cpu":
        return torch.from_numpy(_quads_cpu(ov, None, decide=False)[0])
    return _quad_indices_torch(ov)


def _quad_indices_torch(ov: OVoxel) -> torch.Tensor:
    """Device-agnostic :func:`quad_indices` (sorted keys + searchsorted), used for CUDA tensors."""
    coords, flags = ov.coords, ov.flags.to(torch.bool)
    n = coords.shape[0]
    dev = coords.device
    if n == 0:
        return torch.empty((0, 4), dtype=torch.int64, device=dev)
    need = (flags.unsqueeze(-1) & _NEEDS.to(dev)).any(dim=1)
    nbr = _neighbours_torch(coords, need, ov.resolution)
    flat = torch.nonzero(flags.reshape(-1), as_tuple=False).squeeze(1)
    vox = flat // 3
    slots = _QUAD_SLOTS.to(dev)[flat % 3]                         # (L, 4), -1 = the voxel itself
    q = torch.where(slots < 0, vox.unsqueeze(1), nbr[vox.unsqueeze(1), slots.clamp(min=0)])
    valid = (q >= 0).all(dim=1)
    q, flat = q[valid], flat[valid]
    order = torch.argsort(linear_keys(coords, ov.resolution)[flat // 3] * 3 + flat % 3)
    return q[order]


def _quads_cpu(ov: OVoxel, weights: Optional[torch.Tensor], decide: bool):
    """Quads and their diagonals in one Numba pass (CPU)."""
    c = ov.coords.numpy()
    res = ov.resolution
    if c.shape[0] == 0:  # an empty O-Voxel has no quads (the callers wrap these arrays with torch)
        return np.empty((0, 4), dtype=np.int64), np.empty(0, dtype=np.bool_)
    keys = (c[:, 0].astype(np.int64) * res + c[:, 1]) * res + c[:, 2]
    sk, perm = _sorted_keys_numpy(keys)
    mode = 2 if not decide else (1 if weights is not None else 0)
    w = weights.detach().numpy().astype(np.float64) if mode == 1 else np.zeros(1)
    dv = np.ascontiguousarray(ov.dual_vertices.detach().numpy(), dtype=np.float32)
    with threads_for(c.shape[0]):
        quads, use02 = MK.extract_quads(sk, perm, ov.flags.numpy(), dv, w, mode, res)
    return quads, use02


def orient_faces(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Faces re-wound consistently across manifold edges, each connected component with positive signed
    volume (outward normals for closed surfaces). Runs on CPU; returns faces on the input device."""
    if faces.shape[0] == 0:
        return faces
    if faces.ndim != 2 or faces.shape[1] != 3 or vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {tuple(vertices.shape)} and "
                         f"{tuple(faces.shape)}")
    f = faces.detach().cpu().numpy().astype(np.int64)
    if f.min() < 0 or f.max() >= vertices.shape[0]:
        raise FaceIndexError(f"face indices must lie in [0, {vertices.shape[0]}), got [{f.min()}, {f.max()}]")
    v = vertices.detach().cpu().numpy().astype(np.float64)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    half_keys = lo * (int(v.shape[0]) + 1) + hi
    _, order = _sorted_keys_numpy(half_keys)
    flip = MK.orient_components(f, v, half_keys, order)
    f[flip] = f[flip][:, [0, 2, 1]]
    return torch.from_numpy(f).to(faces.device)


def _split_by_dihedral(verts: torch.Tensor, quads: torch.Tensor) -> torch.Tensor:
    """True where diagonal 0–2 gives the smaller dihedral angle between the two triangles (ties → 0–2)."""
    a, b, c, d = (verts[quads[:, i]].double() for i in range(4))

    def unit(x: torch.Tensor) -> torch.Tensor:
        nrm = x.norm(dim=1, keepdim=True)
        return torch.where(nrm > 0, x / nrm.clamp_min(torch.finfo(x.dtype).tiny), x)

    n_abc = unit(torch.cross(b - a, c - a, dim=1))
    n_acd = unit(torch.cross(c - a, d - a, dim=1))
    n_abd = unit(torch.cross(b - a, d - a, dim=1))
    n_bcd = unit(torch.cross(c - b, d - b, dim=1))
    cos_ac = (n_abc * n_acd).sum(dim=1).clamp(-1, 1)
    cos_bd = (n_abd * n_bcd).sum(dim=1).clamp(-1, 1)
    return cos_ac >= cos_bd - 1e-12   # angle_ac <= angle_bd; near-ties → 0–2


@torch.no_grad()
def _choose_split(verts, quads, weights):
    if weights is None:
        return _split_by_dihedral(verts, quads)
    w = weights[quads]
    return w[:, 0] * w[:, 2] > w[:, 1] * w[:, 3]


def ovoxel_to_mesh(
    ov: OVoxel,
    *,
    split_weights: Optional[torch.Tensor] = None,
    train: bool = False,
    oriented: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Extract the dual mesh of an O-Voxel: ``(vertices float32 (V, 3) world units, faces int64 (F, 3))``.

    Every flagged edge whose 4 voxels exist becomes a quad over their dual vertices (vertex ``i`` is voxel
    ``i``'s dual vertex; all voxels are kept as vertices, as in the official code). Quads are split into
    two triangles along diagonal 0–2 when ``w0·w2 > w1·w3`` and 1–3 otherwise, with ``split_weights``
    (N,) (default: ``ov.split_weights``); without weights, along the diagonal with the smaller dihedral
    angle. ``train=True`` inserts the weighted midpoint ``(w02·mid02 + w13·mid13)/(w02 + w13)`` as a 5th
    vertex and fans 4 triangles, so the mesh is differentiable w.r.t. dual vertices *and* weights.
    Dual vertices are used unclamped (decoder outputs may leave [0, 1]).

    The official winding makes every quad face −axis, so half the faces of a closed surface point inwards;
    ``oriented=True`` re-winds them consistently (outward for closed components, see :func:`orient_faces`).
    Works on CPU and CUDA tensors; gradients flow through ``ov.dual_vertices`` and the weights. An empty
    O-Voxel gives an empty mesh (``(0, 3)`` vertices and faces).
    """
    _check_decodable(ov)
    weights = split_weights if split_weights is not None else ov.split_weights
    if weights is not None and weights.shape != (ov.num_voxels,):
        raise ValueError(f"split_weights must have shape ({ov.num_voxels},), got {tuple(weights.shape)}")
    if train and weights is None:
        raise ValueError("train=True needs split weights (argument or ov.split_weights)")
    dev = ov.dual_vertices.device
    verts = ov.world_vertices()
    faces = None
    if ov.coords.device.type == "cpu" and dev.type == "cpu":
        q_np, u_np = _quads_cpu(ov, None if (train or weights is None) else weights, decide=not train)
        quads = torch.from_numpy(q_np)
        if not train:
            with threads_for(q_np.shape[0]):
                faces = torch.from_numpy(MK.quads_to_faces(q_np, u_np))
    else:
        quads = _quad_indices_torch(ov).to(dev)
    if train:
        qv = verts[quads]                                          # (L, 4, 3)
        w = weights.to(verts.dtype)[quads]
        w02 = (w[:, 0] * w[:, 2]).unsqueeze(1)
        w13 = (w[:, 1] * w[:, 3]).unsqueeze(1)
        mid = (w02 * (qv[:, 0] + qv[:, 2]) * 0.5 + w13 * (qv[:, 1] + qv[:, 3]) * 0.5) / \
            (w02 + w13).clamp_min(torch.finfo(verts.dtype).tiny)
        n = verts.shape[0]
        verts = torch.cat([verts, mid], dim=0)
        quads5 = torch.cat([quads, torch.arange(n, n + quads.shape[0], device=dev).unsqueeze(1)], dim=1)
        faces = quads5[:, _SPLIT_TRAIN.to(dev)].reshape(-1, 3)
    elif faces is None:
        vox_units = ov.coords.to(torch.float64) + ov.dual_vertices.detach().to(torch.float64)
        use02 = _choose_split(vox_units, quads, None if weights is None else weights.detach())
        faces = torch.where(use02.view(-1, 1, 1), quads[:, _SPLIT_02.to(dev)], quads[:, _SPLIT_13.to(dev)])
        faces = faces.reshape(-1, 3)
    if oriented:
        faces = orient_faces(verts, faces)
    return verts, faces
