"""Mesh post-processing before a GLB is written, on the CPU, in the official export's order.

:func:`postprocess_mesh` runs the sequence of the official ``o_voxel.postprocess.to_glb``: fill holes with a
perimeter up to 0.03 → simplify to 3× the face target → clean (remove degenerate and duplicate faces and the
connected components with less area than 1e-5) → fill holes → simplify to the target → clean again. The
simplification is ``fast-simplification`` (quadric decimation); the rest is numpy / scipy here. Each step's
seconds go into the returned report. (The optional remesh and the bake's texel projection onto the
pre-simplification surface are not part of it.)
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any, Optional

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .quality import unique_rows

__all__ = ["DEFAULT_MAX_HOLE_PERIMETER", "DEFAULT_MIN_COMPONENT_AREA", "boundary_loops", "fill_holes",
           "clean_mesh", "postprocess_mesh"]

DEFAULT_MAX_HOLE_PERIMETER = 0.03
"""World units (the object lies in [-0.5, 0.5]³): holes with a longer boundary are left open."""
DEFAULT_MIN_COMPONENT_AREA = 1e-5
"""World units²: connected components with less surface are removed by :func:`clean_mesh` (the largest is kept)."""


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


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, min_component_area: float = DEFAULT_MIN_COMPONENT_AREA
               ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Drop degenerate faces (a repeated vertex or no area), duplicate faces (the same three vertices, either
    winding; the first is kept), connected components (through shared vertices) with less area than
    ``min_component_area`` (never the largest) and unreferenced vertices. Returns ``(vertices, faces, counts
    removed)``."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2]) | (area <= 0)
    f, area = f[~degenerate], area[~degenerate]
    first, _, _ = unique_rows(np.sort(f, axis=1))  # np.unique(axis=0) is many times slower on large meshes
    keep = np.zeros(len(f), bool)
    keep[first] = True
    duplicates = int((~keep).sum())
    f, area = f[keep], area[keep]
    small = 0
    if len(f):
        n = len(v)
        graph = coo_matrix((np.ones(2 * len(f), np.int8), (np.r_[f[:, 0], f[:, 1]], np.r_[f[:, 1], f[:, 2]])),
                           shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        face_label = labels[f[:, 0]]
        comp_area = np.bincount(face_label, weights=area, minlength=labels.max() + 1)
        drop = comp_area < float(min_component_area)
        drop[np.argmax(comp_area)] = False
        small = int(np.count_nonzero(drop[np.unique(face_label)]))
        f = f[~drop[face_label]]
    used, inverse = np.unique(f.reshape(-1), return_inverse=True)
    return v[used], inverse.reshape(-1, 3), {"degenerate_faces": int(degenerate.sum()), "duplicate_faces": duplicates,
                                              "small_components": small}


def _simplify(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    if len(f) <= target:
        return v, f
    import fast_simplification

    v2, f2 = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int64),
                                          target_reduction=1.0 - target / len(f))
    return np.asarray(v2, np.float64), np.asarray(f2, np.int64)


def postprocess_mesh(vertices: Any, faces: Any, *, decimation_target: Optional[int],
                     max_hole_perimeter: float = DEFAULT_MAX_HOLE_PERIMETER,
                     min_component_area: float = DEFAULT_MIN_COMPONENT_AREA) -> tuple[np.ndarray, np.ndarray, dict]:
    """The official export's clean-up (module docstring) down to ``decimation_target`` faces (None: no
    simplification, the hole filling and cleaning only). Returns ``(vertices, faces, report)``; the report
    holds what each step removed or filled and ``timings_s`` per step."""
    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices, np.float64)
    f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces, np.int64).reshape(-1, 3)
    report: dict[str, Any] = {"faces_in": int(len(f)), "holes_filled": 0, "removed": {}, "timings_s": {}}
    clock = [time.perf_counter()]

    def lap(step: str) -> None:
        now = time.perf_counter()
        report["timings_s"][step] = round(report["timings_s"].get(step, 0.0) + now - clock[0], 4)
        clock[0] = now

    def fill(v, f):
        vt, ft, n = fill_holes(torch.from_numpy(v), torch.from_numpy(f), max_hole_perimeter)
        report["holes_filled"] += n
        return vt.numpy().astype(np.float64), ft.numpy().astype(np.int64)

    def clean(v, f):
        v, f, counts = clean_mesh(v, f, min_component_area)
        for k, c in counts.items():
            report["removed"][k] = report["removed"].get(k, 0) + c
        return v, f

    steps = [("fill_holes", fill), ("simplify", lambda v, f: _simplify(v, f, 3 * decimation_target)),
             ("clean", clean), ("fill_holes", fill), ("simplify", lambda v, f: _simplify(v, f, decimation_target)),
             ("clean", clean)]
    for step, fn in steps:
        if step == "simplify" and decimation_target is None:
            continue
        v, f = fn(v, f)
        lap(step)
    report["faces_out"] = int(len(f))
    return v, f, report
