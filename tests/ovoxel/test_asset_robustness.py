"""load_asset on far-from-origin coordinates, skinned glTF meshes and empty files."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh

from trellis2.ovoxel import mesh_to_ovoxel
from trellis2.ovoxel.asset import load_asset, normalize_vertices
from trellis2.ovoxel.errors import AssetLoadError


def _voxel_iou(a, b) -> float:
    ka = {tuple(c) for c in a.coords.tolist()}
    kb = {tuple(c) for c in b.coords.tolist()}
    return len(ka & kb) / max(len(ka | kb), 1)


def _write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _rows(points: np.ndarray) -> np.ndarray:
    """Points in a canonical order (welding orders vertices by their rounded positions)."""
    p = np.asarray(points, np.float64)
    q = np.round(p, 4)
    return p[np.lexsort((q[:, 2], q[:, 1], q[:, 0]))]


@pytest.mark.parametrize("offset", [1e5, 1e6, 1e7])
def test_far_from_origin_mesh_keeps_its_geometry(tmp_path, offset):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    v, f = np.asarray(sphere.vertices, np.float64), np.asarray(sphere.faces)
    near = load_asset(_write_obj(tmp_path / "near.obj", v, f))
    far = load_asset(_write_obj(tmp_path / "far.obj", v + [offset, -2 * offset, 0.5 * offset], f))
    assert far.vertices.shape == near.vertices.shape                  # no vertices merged by rounding
    assert np.abs(_rows(far.vertices) - _rows(near.vertices)).max() < 1e-6
    assert np.allclose(far.center, near.center + [offset, -2 * offset, 0.5 * offset], rtol=0, atol=1e-6)
    # the inverse normalisation puts the file's coordinates back
    back = _rows(far.vertices.astype(np.float64) / far.scale + far.center - [offset, -2 * offset, 0.5 * offset])
    assert np.abs(back - _rows(v)).max() < 1e-5
    iou = _voxel_iou(mesh_to_ovoxel(near.vertices, near.faces, 64), mesh_to_ovoxel(far.vertices, far.faces, 64))
    assert iou >= 0.999, iou


def test_near_origin_normalisation_stays_the_official_float32_one():
    """Close to the origin the float32 rounding of the official toolkit is kept bit for bit; far from it
    the centre is taken out in float64 first."""
    rng = np.random.default_rng(1)
    v = rng.normal(size=(50, 3)) + 3
    out, center, scale = normalize_vertices(v)
    v32 = v.astype(np.float32)
    c32 = (v32.min(0) + v32.max(0)) / np.float32(2)
    assert np.array_equal(out, (v32 - c32) * scale) and np.array_equal(center, c32)
    far, far_center, far_scale = normalize_vertices(v + 1e7)
    assert np.abs(far - out).max() < 1e-6 and np.allclose(far_center, c32.astype(np.float64) + 1e7, rtol=0, atol=1e-5)


# --- skinned glTF ----------------------------------------------------------------------------------


def _box_arrays():
    box = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    return np.asarray(box.vertices, np.float32), np.asarray(box.faces, np.uint16).reshape(-1)


def _box_part(vertices: np.ndarray) -> np.ndarray:
    """The skinned box's vertices (the plain cube fills [2.5, 3.5]³; part order is the loader's)."""
    in_cube = np.all((vertices >= 2.49) & (vertices <= 3.51), axis=1)
    return vertices[~in_cube]


def _skinned_gltf(folder: Path, node_scale: float, joint_matrices=None) -> Path:
    """A box skinned to two joints plus an unskinned unit cube; the skinned node carries ``node_scale``,
    which the specification says to ignore (the joints place the mesh)."""
    folder.mkdir(parents=True, exist_ok=True)
    pos, idx = _box_arrays()
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    cpos, cidx = np.asarray(cube.vertices, np.float32) + np.float32(3.0), np.asarray(cube.faces, np.uint16).reshape(-1)
    n = len(pos)
    joints = np.zeros((n, 4), np.uint8)
    joints[:, 0] = (pos[:, 1] > 0).astype(np.uint8)                    # upper half on joint 1
    weights = np.zeros((n, 4), np.float32)
    weights[:, 0] = 1.0
    ibm = np.stack([np.eye(4, dtype=np.float32)] * 2)                  # joints at the origin, bound there
    chunks = [pos.tobytes(), idx.tobytes(), joints.tobytes(), weights.tobytes(), ibm.transpose(0, 2, 1).tobytes(),
              cpos.tobytes(), cidx.tobytes()]
    views, blob = [], b""
    for c in chunks:
        blob += b"\0" * ((-len(blob)) % 4)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(c)})
        blob += c
    (folder / "rig.bin").write_bytes(blob)
    joint_nodes = [{"name": "root"}, {"name": "upper"}]
    if joint_matrices is not None:
        joint_nodes = [{"name": nm, "matrix": np.asarray(m, np.float64).T.reshape(-1).tolist()}
                       for nm, m in zip(("root", "upper"), joint_matrices)]
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0, 1, 3]}],
        "nodes": [
            {"name": "skinned", "mesh": 0, "skin": 0, "scale": [node_scale] * 3, "translation": [5.0, 0.0, 0.0]},
            joint_nodes[0] | {"children": [2]},
            joint_nodes[1],
            {"name": "plain", "mesh": 1},
        ],
        "skins": [{"joints": [1, 2], "inverseBindMatrices": 4}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "JOINTS_0": 2, "WEIGHTS_0": 3}, "indices": 1}]},
                   {"primitives": [{"attributes": {"POSITION": 5}, "indices": 6}]}],
        "buffers": [{"uri": "rig.bin", "byteLength": len(blob)}],
        "bufferViews": views,
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": n, "type": "VEC3",
             "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
            {"bufferView": 1, "componentType": 5123, "count": len(idx), "type": "SCALAR"},
            {"bufferView": 2, "componentType": 5121, "count": n, "type": "VEC4"},
            {"bufferView": 3, "componentType": 5126, "count": n, "type": "VEC4"},
            {"bufferView": 4, "componentType": 5126, "count": 2, "type": "MAT4"},
            {"bufferView": 5, "componentType": 5126, "count": len(cpos), "type": "VEC3",
             "min": cpos.min(0).tolist(), "max": cpos.max(0).tolist()},
            {"bufferView": 6, "componentType": 5123, "count": len(cidx), "type": "SCALAR"},
        ],
    }
    path = folder / "rig.gltf"
    path.write_text(json.dumps(doc))
    return path


def test_skinned_mesh_ignores_its_node_transform(tmp_path):
    rig = load_asset(_skinned_gltf(tmp_path / "a", node_scale=0.025), normalize=False, z_up=False)
    pos, _ = _box_arrays()
    skinned = _box_part(rig.vertices)
    # the skinned box keeps its authored size and place (joints and bind matrices are identities)
    assert np.allclose(skinned.max(0) - skinned.min(0), [1.0, 2.0, 0.5], atol=1e-6)
    assert np.allclose(skinned.mean(0), 0.0, atol=1e-6)
    # and the same file normalised: the box spans a large part of the cube, not 2.5 % of it
    norm = load_asset(_skinned_gltf(tmp_path / "b", node_scale=0.025))
    box = norm.vertices / norm.scale + norm.center            # back in file units to find the box
    box = _box_part(box) * norm.scale
    assert (box.max(0) - box.min(0)).max() > 0.3


def test_skinned_mesh_follows_its_joints(tmp_path):
    """Both joints moved by the same transform (the rig's bind pose moved as a whole): the mesh moves with them."""
    move = np.eye(4)
    move[:3, :3] *= 2.0
    move[:3, 3] = [0.0, 0.0, 10.0]
    rig = load_asset(_skinned_gltf(tmp_path, node_scale=0.025, joint_matrices=[move, np.eye(4)]),
                     normalize=False, z_up=False)
    pos, _ = _box_arrays()
    # joint 1 is a child of joint 0, so both world transforms are `move`
    got = _box_part(rig.vertices)
    assert np.allclose(np.sort(got, axis=0), np.sort(pos * 2.0 + [0, 0, 10], axis=0), atol=1e-5)


def test_skinned_mesh_with_posed_joints_uses_its_weights(tmp_path):
    """Joints in different poses: each vertex follows the joint its weights name (linear blend skinning)."""
    lift = np.eye(4)
    lift[:3, 3] = [0.0, 1.0, 0.0]
    rig = load_asset(_skinned_gltf(tmp_path, node_scale=0.025, joint_matrices=[np.eye(4), lift]),
                     normalize=False, z_up=False)
    pos, _ = _box_arrays()
    expected = pos + np.where(pos[:, 1:2] > 0, [0.0, 1.0, 0.0], 0.0)
    got = _box_part(rig.vertices)
    # welding may reorder vertices: compare as sets of points
    assert np.allclose(np.sort(got, axis=0), np.sort(expected.astype(np.float32), axis=0), atol=1e-5)


def test_empty_file_is_a_clear_load_error(tmp_path):
    empty = tmp_path / "empty.glb"
    empty.write_bytes(b"")
    with pytest.raises(AssetLoadError, match="empty"):
        load_asset(empty)
