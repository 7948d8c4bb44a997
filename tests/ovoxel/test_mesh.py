"""O-Voxel → mesh: quads, split rules, train mode, orientation, CPU/torch agreement."""

import numpy as np
import pytest
import torch
import trimesh

from trellis2.ovoxel import OVoxel, mesh_to_ovoxel, orient_faces, ovoxel_to_mesh, quad_indices
from trellis2.ovoxel import mesh as mesh_module
from ovoxel_testutils import icosphere


@pytest.fixture(scope="module")
def sphere_ov():
    v, f = icosphere(subdivisions=4)
    return mesh_to_ovoxel(v, f, 48)


def _outward_fraction(v, f):
    m = trimesh.Trimesh(v.detach().numpy(), f.numpy(), process=False)
    return float((np.einsum("ij,ij->i", m.face_normals, m.triangles_center) > 0).mean())


def test_official_winding_is_unoriented_and_oriented_option_fixes_it(sphere_ov):
    v, f = ovoxel_to_mesh(sphere_ov)
    assert _outward_fraction(v, f) == pytest.approx(0.5, abs=0.01)      # official: half point inwards
    v2, f2 = ovoxel_to_mesh(sphere_ov, oriented=True)
    assert _outward_fraction(v2, f2) == 1.0
    assert trimesh.Trimesh(v2.numpy(), f2.numpy(), process=False).is_winding_consistent
    # orientation only re-winds: the same triangles as vertex sets
    assert torch.equal(torch.sort(f, dim=1).values.sort(dim=0).values,
                       torch.sort(f2, dim=1).values.sort(dim=0).values)


def test_quads_use_official_offsets_and_vertex_order():
    coords = torch.tensor([[1, 1, 1], [1, 1, 2], [1, 2, 2], [1, 2, 1]], dtype=torch.int32)
    flags = torch.zeros(4, 3, dtype=torch.bool)
    flags[0, 0] = True                                   # x edge at the max corner of (1,1,1)
    ov = OVoxel(8, coords, torch.full((4, 3), 0.5), flags)
    assert quad_indices(ov).tolist() == [[0, 1, 2, 3]]   # (0,0,0) (0,0,1) (0,1,1) (0,1,0)
    missing = OVoxel(8, coords[:3], torch.full((3, 3), 0.5), flags[:3])
    assert quad_indices(missing).shape[0] == 0           # a quad needs all 4 voxels


def test_split_weight_rule_and_train_mode():
    coords = torch.tensor([[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]], dtype=torch.int32)   # z quad
    flags = torch.zeros(4, 3, dtype=torch.bool)
    flags[0, 2] = True
    dv = torch.rand(4, 3, requires_grad=True)
    ov = OVoxel(4, coords, dv, flags)
    w = torch.tensor([2.0, 1.0, 2.0, 1.0])              # w0·w2 > w1·w3 → diagonal 0–2
    _, f = ovoxel_to_mesh(ov, split_weights=w)
    assert f.tolist() == [[0, 1, 2], [0, 2, 3]]
    _, f = ovoxel_to_mesh(ov, split_weights=torch.tensor([1.0, 2.0, 1.0, 2.0]))
    assert f.tolist() == [[0, 1, 3], [3, 1, 2]]
    wt = torch.tensor([2.0, 1.0, 3.0, 1.0], requires_grad=True)
    v, f = ovoxel_to_mesh(ov, split_weights=wt, train=True)
    assert v.shape[0] == 5 and f.tolist() == [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
    quad = v[:4]
    w02, w13 = 6.0, 1.0
    expected = (w02 * (quad[0] + quad[2]) / 2 + w13 * (quad[1] + quad[3]) / 2) / (w02 + w13)
    assert torch.allclose(v[4], expected)
    v[4].sum().backward()
    assert dv.grad is not None and dv.grad.abs().sum() > 0
    assert wt.grad is not None and wt.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="split weights"):
        ovoxel_to_mesh(OVoxel(4, coords, dv.detach(), flags), train=True)


def _angle(p, q, r, s_):
    n1 = np.cross(q - p, r - p)
    n2 = np.cross(r - p, s_ - p) if s_ is not None else None
    return n1, n2


def test_dihedral_rule_picks_the_flatter_diagonal():
    coords = torch.tensor([[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]], dtype=torch.int32)
    flags = torch.zeros(4, 3, dtype=torch.bool)
    flags[0, 2] = True
    rng = np.random.default_rng(0)

    def ang(u, v):
        c = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
        return np.arccos(np.clip(c, -1, 1))

    for _ in range(50):
        dv = torch.from_numpy(rng.random((4, 3)).astype(np.float32))
        _, f = ovoxel_to_mesh(OVoxel(4, coords, dv, flags))
        p = (coords.double() + dv.double()).numpy()
        a02 = ang(np.cross(p[1] - p[0], p[2] - p[0]), np.cross(p[2] - p[0], p[3] - p[0]))
        a13 = ang(np.cross(p[1] - p[0], p[3] - p[0]), np.cross(p[2] - p[1], p[3] - p[1]))
        expected = [[0, 1, 2], [0, 2, 3]] if a02 <= a13 else [[0, 1, 3], [3, 1, 2]]
        if abs(a02 - a13) > 1e-6:
            assert f.tolist() == expected


def test_cpu_fast_path_agrees_with_the_device_agnostic_torch_path(sphere_ov):
    ov = sphere_ov
    q_fast = quad_indices(ov)
    q_torch = mesh_module._quad_indices_torch(ov)
    assert torch.equal(q_fast, q_torch)
    vox = ov.coords.double() + ov.dual_vertices.double()
    q, use02 = mesh_module._quads_cpu(ov, None, decide=True)
    assert torch.equal(torch.from_numpy(use02), mesh_module._split_by_dihedral(vox, q_torch))
    w = torch.rand(ov.num_voxels)
    _, use02w = mesh_module._quads_cpu(ov, w, decide=True)
    assert torch.equal(torch.from_numpy(use02w), mesh_module._choose_split(vox, q_torch, w))


def test_decoder_range_dual_vertices_are_not_clamped(sphere_ov):
    ov = sphere_ov
    stretched = OVoxel(ov.resolution, ov.coords, ov.dual_vertices * 2.0 - 0.5, ov.flags)
    v, _ = ovoxel_to_mesh(stretched)
    expected = (ov.coords.float() + stretched.dual_vertices) / ov.resolution - 0.5
    assert torch.allclose(v, expected)


def test_vertex_order_and_differentiability(sphere_ov):
    dv = sphere_ov.dual_vertices.clone().requires_grad_(True)
    ov = OVoxel(sphere_ov.resolution, sphere_ov.coords, dv, sphere_ov.flags)
    v, f = ovoxel_to_mesh(ov)
    assert v.dtype == torch.float32 and f.dtype == torch.int64 and v.shape[0] == ov.num_voxels
    v[f].sum().backward()
    assert dv.grad is not None and float(dv.grad.abs().sum()) > 0


def test_orient_faces_on_a_randomly_flipped_closed_mesh():
    s = trimesh.creation.icosphere(3)
    f = np.asarray(s.faces).copy()
    flip = np.random.default_rng(0).random(len(f)) < 0.5
    f[flip] = f[flip][:, ::-1]
    out = orient_faces(torch.from_numpy(np.asarray(s.vertices)), torch.from_numpy(f))
    m = trimesh.Trimesh(np.asarray(s.vertices), out.numpy(), process=False)
    assert m.is_winding_consistent and m.volume > 0


def test_malformed_ovoxels_raise_instead_of_crashing(sphere_ov):
    from trellis2.ovoxel import FaceIndexError, InvalidOVoxelError

    ov = sphere_ov
    short = OVoxel(ov.resolution, ov.coords, ov.dual_vertices[:-5], ov.flags)
    with pytest.raises(InvalidOVoxelError, match="dual_vertices must have shape"):
        ovoxel_to_mesh(short)
    outside = OVoxel(ov.resolution, ov.coords + ov.resolution, ov.dual_vertices, ov.flags)
    with pytest.raises(InvalidOVoxelError, match="coords must lie"):
        ovoxel_to_mesh(outside)
    with pytest.raises(FaceIndexError):
        orient_faces(torch.zeros(3, 3), torch.tensor([[0, 1, 5]]))


@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize("oriented", [False, True])
def test_empty_ovoxel_gives_an_empty_mesh(train, oriented):
    empty = OVoxel(16, torch.zeros((0, 3), dtype=torch.int32), torch.zeros((0, 3)), torch.zeros((0, 3), dtype=torch.bool),
                   split_weights=torch.ones(0) if train else None)
    v, f = ovoxel_to_mesh(empty, train=train, oriented=oriented)
    assert v.shape == (0, 3) and f.shape == (0, 3) and f.dtype == torch.int64 and v.dtype == torch.float32
    assert quad_indices(empty).shape == (0, 4)
