"""What a user checks before shipping a mesh: its topology and its defects, measured (:func:`mesh_quality`).

The figures are of the mesh as geometry: vertices at one position are welded first (a GLB splits vertices along
UV seams; those splits are not holes). Then

* ``components`` — connected sets of faces (through shared vertices);
* ``boundary_edges`` (edges of one face) and ``holes`` (connected loops of boundary edges);
* ``non_manifold_edges`` (edges of three or more faces) and ``non_manifold_vertices`` (a vertex whose faces
  form more than one fan, e.g. two cones touching at their tips);
* ``watertight`` — faces, no boundary edge and no non-manifold edge;
* ``degenerate_faces`` (a repeated vertex or no area) and ``duplicate_faces`` (the same three vertices again);
* ``self_intersections`` — pairs of faces that share no vertex and cross (an edge of one passes through the
  other; coplanar overlaps are not counted). The candidates are the pairs whose bounding spheres meet; past
  ``max_pair_checks`` a random subset is tested and the count is scaled up (``self_intersections_exhaustive``
  false);
* ``inner_shells`` — components that no ray leaving them reaches the outside from: rays from sample points of
  each component along both normals and random directions; a component from which none escapes is hidden
  inside others (an open outer surface lets rays out through its holes: what is visible through them is not
  inner).

Pure numpy / scipy, and open3d's ray caster (Embree) for the inner shells.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import AssetLoadError

__all__ = ["mesh_quality", "weld_vertices", "QUALITY_KEYS", "quality_table", "file_quality", "unique_rows"]

QUALITY_KEYS = ("faces", "vertices", "components", "boundary_edges", "holes", "non_manifold_edges",
                "non_manifold_vertices", "watertight", "self_intersections", "inner_shells", "duplicate_faces",
                "degenerate_faces")
"""The figures of :func:`mesh_quality`, in the order reports print them."""

_WELD_TOL = 1e-9      # of the bounding-box diagonal: positions closer than this are one vertex
_AREA_TOL = 1e-14     # of the squared diagonal: faces with less area are degenerate
_CHUNK = 200_000      # face pairs per vectorised intersection test


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(rows, axis=0, return_index, return_inverse, return_counts)`` of an (N, k) integer array
    (first index, inverse, counts), by a lexicographic sort: many times faster than ``axis=0``."""
    order = np.lexsort(rows.T[::-1])
    srt = rows[order]
    new = np.ones(len(rows), bool)
    new[1:] = (srt[1:] != srt[:-1]).any(1)
    group = np.cumsum(new) - 1
    inverse = np.empty(len(rows), np.int64)
    inverse[order] = group
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, len(rows)))
    return order[starts], inverse, counts


def weld_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One vertex per position (within 1e-9 of the bounding-box diagonal); unreferenced vertices dropped."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size == 0:
        return v[:0], f
    used, inverse = np.unique(f.reshape(-1), return_inverse=True)
    v = v[used]
    scale = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    keys = np.round((v - v.min(0)) / (scale * _WELD_TOL)).astype(np.int64)
    first, weld, _ = unique_rows(keys)
    return v[first], weld[inverse].reshape(-1, 3)


def _components(num_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """(count, per-face label) of the face sets connected through shared vertices."""
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(num_vertices, num_vertices))
    _, labels = connected_components(graph, directed=False)
    face_labels = labels[faces[:, 0]]
    unique, face_labels = np.unique(face_labels, return_inverse=True)
    return int(unique.size), face_labels


def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-edges ``(F*3, 2)`` (corner i → i+1), the index of each one's undirected edge, and the edge counts."""
    half = np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2)
    _, edge_of, counts = unique_rows(np.sort(half, axis=1))
    return half, edge_of, counts


def _holes(half: np.ndarray, edge_of: np.ndarray, counts: np.ndarray, num_vertices: int) -> int:
    boundary = half[counts[edge_of] == 1]
    if boundary.size == 0:
        return 0
    graph = coo_matrix((np.ones(len(boundary), np.int8), (boundary[:, 0], boundary[:, 1])),
                       shape=(num_vertices, num_vertices))
    _, labels = connected_components(graph, directed=False)
    return int(np.unique(labels[np.unique(boundary)]).size)


def _non_manifold_vertices(faces: np.ndarray, half: np.ndarray, edge_of: np.ndarray) -> int:
    """Vertices whose face corners fall into more than one fan (corners joined across shared edges)."""
    num_corners = faces.size
    order = np.argsort(edge_of, kind="stable")
    same = edge_of[order[1:]] == edge_of[order[:-1]]
    a, b = order[:-1][same], order[1:][same]  # half-edges of one undirected edge, chained
    # half-edge h = corner h (its start) → corner next(h); the two half-edges of an edge may run either way
    nxt = lambda h: (h // 3) * 3 + (h % 3 + 1) % 3  # noqa: E731
    ha, hb = half[a], half[b]
    aligned = ha[:, 0] == hb[:, 0]
    rows = np.concatenate([a, nxt(a)])
    cols = np.concatenate([np.where(aligned, b, nxt(b)), np.where(aligned, nxt(b), b)])
    graph = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(num_corners, num_corners))
    _, fan = connected_components(graph, directed=False)
    first, _, _ = unique_rows(np.stack([faces.reshape(-1), fan], 1))
    per_vertex = np.bincount(faces.reshape(-1)[first])
    return int((per_vertex > 1).sum())


def _segments_cross(p: np.ndarray, q: np.ndarray, tri: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(N,) whether segment p→q passes through the interior of triangle ``tri`` (N, 3, 3) (Möller–Trumbore)."""
    d = q - p
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-20
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p - tri[:, 0]
    u = inv * np.einsum("ij,ij->i", s, h)
    qv = np.cross(s, e1)
    v = inv * np.einsum("ij,ij->i", d, qv)
    t = inv * np.einsum("ij,ij->i", e2, qv)
    return ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (t > eps) & (t < 1 - eps)


def _candidate_pairs(tris: np.ndarray) -> np.ndarray:
    """(P, 2) face pairs whose bounding spheres (centroid, farthest corner) meet."""
    centers = tris.mean(1)
    radius = np.linalg.norm(tris - centers[:, None], axis=2).max(1)
    big = radius > 4.0 * np.median(radius)
    small = np.flatnonzero(~big)
    pairs = []
    if small.size > 1:
        r = 2.0 * float(radius[small].max())
        found = cKDTree(centers[small]).query_pairs(r, output_type="ndarray")
        pairs.append(small[found])
    tree = cKDTree(centers)
    for i in np.flatnonzero(big):  # few large faces (CAD panels): each against everything near it
        near = np.asarray(tree.query_ball_point(centers[i], float(radius[i] + radius.max())), dtype=np.int64)
        near = near[(near != i) & (~big[near] | (near > i))]
        pairs.append(np.stack([np.full(near.size, i), near], 1))
    if not pairs:
        return np.zeros((0, 2), np.int64)
    pairs = np.concatenate(pairs).astype(np.int64)
    d = np.linalg.norm(centers[pairs[:, 0]] - centers[pairs[:, 1]], axis=1)
    return pairs[d <= radius[pairs[:, 0]] + radius[pairs[:, 1]]]


def _self_intersections(v: np.ndarray, f: np.ndarray, max_pair_checks: int, rng: np.random.Generator
                        ) -> tuple[int, bool, int]:
    """(crossing pairs, whether every candidate was tested, candidates tested)."""
    tris = v[f]
    pairs = _candidate_pairs(tris)
    share = (f[pairs[:, 0]][:, :, None] == f[pairs[:, 1]][:, None, :]).any((1, 2))
    pairs = pairs[~share]
    total = len(pairs)
    exhaustive = total <= max_pair_checks
    if not exhaustive:
        pairs = pairs[rng.choice(total, size=max_pair_checks, replace=False)]
    hits = 0
    for lo in range(0, len(pairs), _CHUNK):
        a, b = tris[pairs[lo:lo + _CHUNK, 0]], tris[pairs[lo:lo + _CHUNK, 1]]
        cross = np.zeros(len(a), bool)
        for i in range(3):
            j = (i + 1) % 3
            cross |= _segments_cross(a[:, i], a[:, j], b) | _segments_cross(b[:, i], b[:, j], a)
        hits += int(cross.sum())
    if not exhaustive and len(pairs):
        hits = int(round(hits * total / len(pairs)))
    return hits, exhaustive, len(pairs)


def _inner_shells(v: np.ndarray, f: np.ndarray, labels: np.ndarray, count: int, samples: int,
                  rng: np.random.Generator) -> int:
    """Components from whose sample points no ray (along ±normal, or random directions) escapes the mesh."""
    if count <= 1:
        return 0
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    tris = v[f]
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    areas = np.linalg.norm(normals, axis=1)
    normals = normals / np.maximum(areas, 1e-30)[:, None]
    eps = 1e-6 * float(np.linalg.norm(v.max(0) - v.min(0)))
    origins, dirs, owner = [], [], []
    for c in range(count):
        faces_c = np.flatnonzero((labels == c) & (areas > 0))
        if faces_c.size == 0:
            continue
        pick = rng.choice(faces_c, size=samples, p=areas[faces_c] / areas[faces_c].sum())
        bary = rng.dirichlet(np.ones(3), size=samples)
        points = np.einsum("ij,ijk->ik", bary, tris[pick])
        n = normals[pick]
        rand = rng.normal(size=(samples, 3))
        rand /= np.linalg.norm(rand, axis=1, keepdims=True)
        side = np.sign(np.einsum("ij,ij->i", rand, n))[:, None]
        for o, d in ((points + eps * n, n), (points - eps * n, -n), (points + eps * side * n, rand)):
            origins.append(o)
            dirs.append(d)
            owner.append(np.full(samples, c))
    rays = np.concatenate([np.concatenate(origins), np.concatenate(dirs)], 1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    escaped = np.zeros(count, bool)
    escaped[np.concatenate(owner)[~np.isfinite(t_hit)]] = True
    present = np.unique(labels[areas > 0])
    return int((~escaped[present]).sum())


def mesh_quality(vertices: Any, faces: Any, *, max_pair_checks: int = 2_000_000, shell_samples: int = 16,
                 seed: int = 0) -> dict[str, Any]:
    """The figures of :data:`QUALITY_KEYS` for a triangle mesh (see the module docstring), plus
    ``self_intersections_exhaustive``, ``self_intersection_pairs_tested`` and ``seconds`` (the report's own time).

    ``vertices``: (V, 3) floats; ``faces``: (F, 3) vertex indices (numpy arrays, torch tensors or lists)."""
    t0 = time.perf_counter()
    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh_quality takes (V, 3) vertices and (F, 3) faces, got {v.shape} and {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices out of range [0, {len(v)})")
    if not np.isfinite(v).all():
        raise ValueError("vertices are not all finite")
    rng = np.random.default_rng(seed)
    report: dict[str, Any] = {"faces": int(len(f)), "vertices": int(len(v))}
    if len(f) == 0:
        return {**report, **{k: 0 for k in QUALITY_KEYS[2:]}, "watertight": False,
                "self_intersections_exhaustive": True, "self_intersection_pairs_tested": 0,
                "welded_vertices": 0, "seconds": round(time.perf_counter() - t0, 4)}
    wv, wf = weld_vertices(v, f)
    diag = float(np.linalg.norm(wv.max(0) - wv.min(0))) or 1.0
    tri = wv[wf]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    repeated = (wf[:, 0] == wf[:, 1]) | (wf[:, 1] == wf[:, 2]) | (wf[:, 0] == wf[:, 2])
    degenerate = repeated | (area2 <= _AREA_TOL * diag * diag)
    good = wf[~repeated]
    duplicate = len(good) - len(unique_rows(np.sort(good, axis=1))[0])
    count, labels = _components(len(wv), good)
    half, edge_of, counts = _edges(good)
    boundary, non_manifold = int((counts == 1).sum()), int((counts > 2).sum())
    crossings, exhaustive, tested = _self_intersections(wv, good, int(max_pair_checks), rng)
    report.update({
        "welded_vertices": int(len(wv)),
        "components": count,
        "boundary_edges": boundary,
        "holes": _holes(half, edge_of, counts, len(wv)),
        "non_manifold_edges": non_manifold,
        "non_manifold_vertices": _non_manifold_vertices(good, half, edge_of),
        "watertight": bool(len(good) and boundary == 0 and non_manifold == 0),
        "self_intersections": crossings,
        "self_intersections_exhaustive": exhaustive,
        "self_intersection_pairs_tested": tested,
        "inner_shells": _inner_shells(wv, good, labels, count, int(shell_samples), rng),
        "duplicate_faces": int(duplicate),
        "degenerate_faces": int(degenerate.sum()),
    })
    report["seconds"] = round(time.perf_counter() - t0, 4)
    return report


def file_quality(path: Any, **kwargs: Any) -> dict[str, Any]:
    """:func:`mesh_quality` of a mesh file (every part of a scene placed by its transform, as trimesh loads it;
    any format trimesh reads), with ``file``."""
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise AssetLoadError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise AssetLoadError(f"{path}: no triangles")
    return {"file": str(path), **mesh_quality(np.asarray(mesh.vertices), np.asarray(mesh.faces), **kwargs)}


def quality_table(reports: list[dict[str, Any]]) -> str:
    """Reports of :func:`mesh_quality` (with ``file`` or ``name``) as a Markdown table, one row each."""
    heads = ["mesh", *QUALITY_KEYS, "s"]
    lines = ["| " + " | ".join(h.replace("_", " ") for h in heads) + " |", "|---|" + "---:|" * (len(heads) - 1)]
    for r in reports:
        name = Path(str(r.get("file", r.get("name", "")))).name
        cells = []
        for k in QUALITY_KEYS:
            value = r[k]
            if k == "watertight":
                value = "yes" if value else "no"
            elif k == "self_intersections" and not r.get("self_intersections_exhaustive", True):
                value = f"~{value}"
            cells.append(str(value))
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {r['seconds']:.2f} |")
    return "\n".join(lines)
