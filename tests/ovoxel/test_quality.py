"""mesh_quality on meshes whose defects are known by construction."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from trellis2.ovoxel.quality import QUALITY_KEYS, mesh_quality, weld_vertices


def _box(center=(0.0, 0.0, 0.0), size=1.0) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=(size, size, size))
    box.apply_translation(center)
    return box


def _join(*meshes) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.util.concatenate(meshes)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_a_closed_box_is_one_watertight_component_without_defects():
    box = _box()
    q = mesh_quality(box.vertices, box.faces)
    assert set(QUALITY_KEYS) <= set(q)
    assert (q["faces"], q["vertices"], q["components"]) == (12, 8, 1)
    assert q["watertight"] and q["boundary_edges"] == q["holes"] == 0
    assert q["non_manifold_edges"] == q["non_manifold_vertices"] == 0
    assert q["self_intersections"] == q["inner_shells"] == q["duplicate_faces"] == q["degenerate_faces"] == 0
    assert q["self_intersections_exhaustive"]


def test_vertices_split_along_seams_are_welded_first():
    box = _box()
    v = box.vertices[box.faces].reshape(-1, 3)  # every face its own three vertices, as a UV-split GLB
    f = np.arange(len(v)).reshape(-1, 3)
    q = mesh_quality(v, f)
    assert q["vertices"] == 36 and q["welded_vertices"] == 8 and q["watertight"] and q["components"] == 1
    wv, wf = weld_vertices(v, f)
    assert len(wv) == 8 and np.allclose(wv[wf], v[f])


def test_a_missing_face_is_one_hole_of_three_boundary_edges():
    box = _box()
    q = mesh_quality(box.vertices, box.faces[1:])
    assert not q["watertight"] and q["boundary_edges"] == 3 and q["holes"] == 1
    far = next(i for i in range(1, 12) if not set(box.faces[i]) & set(box.faces[0]))  # shares no vertex
    two = mesh_quality(box.vertices, np.delete(box.faces, [0, far], axis=0))
    assert two["holes"] == 2 and two["boundary_edges"] == 6


def test_a_box_inside_a_box_is_an_inner_shell_and_crossing_boxes_intersect():
    inner = mesh_quality(*_join(_box(size=2.0), _box(size=0.5)))
    assert inner["components"] == 2 and inner["inner_shells"] == 1 and inner["self_intersections"] == 0
    apart = mesh_quality(*_join(_box(), _box(center=(3.0, 0, 0))))
    assert apart["components"] == 2 and apart["inner_shells"] == 0
    crossing = mesh_quality(*_join(_box(), _box(center=(0.5, 0.3, 0.2))))
    assert crossing["self_intersections"] > 0 and crossing["inner_shells"] == 0


def test_two_cones_touching_at_a_tip_make_a_non_manifold_vertex():
    a = trimesh.creation.cone(radius=0.5, height=1.0, sections=8)
    b = a.copy()
    b.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))
    b.apply_translation((0, 0, 2.0))  # tip to tip at z = 1
    q = mesh_quality(*_join(a, b))
    assert q["non_manifold_vertices"] == 1 and q["non_manifold_edges"] == 0 and q["components"] == 1


def test_a_fin_of_three_faces_on_an_edge_and_duplicate_and_degenerate_faces_are_counted():
    box = _box()
    v = np.vstack([box.vertices, [[0.0, 0.0, 3.0]]])
    edge = box.faces[0][:2]
    fin = mesh_quality(v, np.vstack([box.faces, [[edge[0], edge[1], 8]]]))
    assert fin["non_manifold_edges"] == 1 and not fin["watertight"] and fin["boundary_edges"] == 2
    extra = mesh_quality(box.vertices, np.vstack([box.faces, box.faces[:1][:, ::-1], [[0, 0, 1]]]))
    assert extra["duplicate_faces"] == 1 and extra["degenerate_faces"] == 1
    assert extra["non_manifold_edges"] == 3  # the copy's three edges now have three faces each


def test_the_intersection_count_past_the_budget_is_an_estimate_from_a_sample():
    v, f = _join(_box(), _box(center=(0.5, 0.3, 0.2)))
    full = mesh_quality(v, f)
    part = mesh_quality(v, f, max_pair_checks=20)
    assert full["self_intersections_exhaustive"] and not part["self_intersections_exhaustive"]
    assert part["self_intersection_pairs_tested"] == 20 and part["self_intersections"] > 0


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="out of range"):
        mesh_quality(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(ValueError, match="finite"):
        mesh_quality([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]])
    assert mesh_quality(np.zeros((0, 3)), np.zeros((0, 3), np.int64))["faces"] == 0


def test_the_clean_up_removes_duplicates_degenerates_and_specks_and_keeps_the_largest_part():
    from trellis2.ovoxel.postprocess import clean_mesh, postprocess_mesh

    big, speck = _box(size=1.0), _box(center=(3.0, 0, 0), size=1e-3)  # a speck of 6e-6 area
    v, f = _join(big, speck)
    f = np.vstack([f, f[:1][:, ::-1], [[0, 0, 1]]])  # a duplicate (other winding) and a degenerate face
    cv, cf, removed = clean_mesh(v, f)
    assert removed == {"degenerate_faces": 1, "duplicate_faces": 1, "small_components": 1}
    q = mesh_quality(cv, cf)
    assert q["watertight"] and q["components"] == 1 and q["faces"] == 12 and len(cv) == 8
    only_speck = clean_mesh(speck.vertices, speck.faces)[1]
    assert len(only_speck) == 12  # the largest part is kept however small
    sphere = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    pv, pf, report = postprocess_mesh(sphere.vertices, sphere.faces, decimation_target=1000)
    assert report["faces_in"] == 5120 and len(pf) == report["faces_out"] <= 1000
    assert list(report["timings_s"]) == ["fill_holes", "simplify", "clean"]
    assert mesh_quality(pv, pf)["components"] == 1
