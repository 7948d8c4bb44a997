"""Mesh post-processing of generated O-Voxels: hole filling before simplification and texture baking."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch

__all__ = ["DEFAULT_MAX_HOLE_PERIMETER", "boundary_loops", "fill_holes"]

DEFAULT_MAX_HOLE_PERIMETER = 0.03
"""World units (the object lies in [-0.5, 0.5]³): holes with a longer boundary are left open."""


def boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Closed loops of boundary edges (edges used by one face), each as the vertex sequence along the
    faces' own edge direction. Loops through a vertex with several boundary edges leaving it are skipped."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.reshape(-1)] == 1]
    nxt: dict[int, list[int]] = defaultdict(list)
    for a, b in boundary.tolist():
        nxt[a].append(b)
    loops, visited = [], set()
    for start in sorted(nxt):
        if start in visited or len(nxt[start]) != 1:
            continue
        loop, v, ok = [start], nxt[start][0], True
        while v != start:
            if v in visited or len(nxt.get(v, ())) != 1 or len(loop) > len(boundary):
                ok = False
                break
            loop.append(v)
            v = nxt[v][0]
        visited.update(loop)
        if ok and len(loop) >= 3:
            loops.append(loop)
    return loops


def fill_holes(vertices: torch.Tensor, faces: torch.Tensor,
               max_perimeter: float = DEFAULT_MAX_HOLE_PERIMETER) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Close every boundary loop whose perimeter is at most ``max_perimeter`` with a fan around its centroid
    (wound against the loop's faces, so orientation is kept). Returns ``(vertices, faces, holes filled)``."""
    v = vertices.detach().cpu().numpy().astype(np.float64)
    f = faces.detach().cpu().numpy().astype(np.int64).reshape(-1, 3)
    if f.shape[0] == 0:
        return vertices, faces, 0
    new_v, new_f = [], []
    for loop in boundary_loops(f):
        ring = v[loop]
        perimeter = float(np.linalg.norm(ring - np.roll(ring, -1, axis=0), axis=1).sum())
        if perimeter > max_perimeter:
            continue
        c = v.shape[0] + len(new_v)
        new_v.append(ring.mean(axis=0))
        for a, b in zip(loop, loop[1:] + loop[:1]):
            new_f.append((b, a, c))
    if not new_v:
        return vertices, faces, 0
    v_out = torch.from_numpy(np.concatenate([v, np.asarray(new_v)], 0)).to(vertices.dtype)
    f_out = torch.from_numpy(np.concatenate([f, np.asarray(new_f, dtype=np.int64)], 0))
    return v_out, f_out, len(new_v)
