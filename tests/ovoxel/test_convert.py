"""mesh → O-Voxel: official compatibility, geometric properties of the round trip, bad input."""

import numpy as np
import pytest
import torch
import trimesh

from trellis2.ovoxel import (EmptyMeshError, FaceIndexError, MeshInputError, NonFiniteVerticesError,
                             mesh_to_ovoxel, ovoxel_to_mesh)
from trellis2.ovoxel.asset import load_asset, normalize_vertices
from trellis2.ovoxel.convert import check_mesh_arrays
from trellis2.ovoxel.distance import hausdorff_distance, point_mesh_distance

from ovoxel_testutils import SCALE, boundary_and_nonmanifold_edges, icosphere

# Voxel counts of the official converter (reference-figures.md): toolkit weights, aabb [-0.5, 0.5]³,
# meshes in their file axes (loaded without the glTF Y-up → Z-up turn). The converter's scan lines run
# along fixed axes, so it is not rotation-equivariant: in the Z-up frame all counts still match except
# pins (+294 voxels @64, +1220 @256), which is why the comparison loads with z_up=False.
OFFICIAL_COUNTS = {
    "AlphaBlendModeTest": (3908, 65966), "BoxTextured": (23816, 390152), "Duck": (15133, 242556),
    "Silver": (3519, 56833), "bunny": (13852, 221510), "fandisk": (10530, 167833), "fuze": (5211, 84989),
    "monkey": (9782, 160792), "nested": (3246, 51338), "pins": (8924, 147520),
    "quadknot": (21215, 340387), "soup": (68646, 1319885), "teapot": (7134, 115587),
    "tube": (3584, 65952), "wallhole": (14452, 232564),
}


def _flag_closure_holds(ov) -> bool:
    """Every flagged edge has its 4 voxels (true by construction for converted meshes)."""
    from trellis2.ovoxel import quad_indices

    return quad_indices(ov).shape[0] == int(ov.flags.sum())


@pytest.mark.slow
def _reference_input(path):
    """The mesh the reference figures were made from: the file's scene with its node transforms. For a
    skinned glTF (Silver) that differs from ``load_asset``, which poses skinned meshes by their joints."""
    if path.suffix.lower() not in (".glb", ".gltf") or "skins" not in path.read_bytes()[:1 << 16].decode("latin-1"):
        asset = load_asset(path, z_up=False)
        return asset.vertices, asset.faces
    mesh = trimesh.load(path, process=False, force="mesh")
    return normalize_vertices(np.asarray(mesh.vertices))[0], np.asarray(mesh.faces)


def test_voxel_counts_match_the_official_converter(mesh_files):
    for name, (n64, n256) in OFFICIAL_COUNTS.items():
        vertices, faces = _reference_input(mesh_files[name])
        for res, expected in ((64, n64), (256, n256)):
            ov = mesh_to_ovoxel(vertices, faces, res)
            assert ov.num_voxels == expected, f"{name} @{res}: {ov.num_voxels} voxels, official {expected}"
            dv = ov.dual_vertices
            assert float(dv.min()) >= 0.0 and float(dv.max()) <= 1.0
            assert _flag_closure_holds(ov), name


@pytest.mark.parametrize("res", [32, 64, 256])
def test_sphere_round_trip(sphere, res):
    v, f = sphere
    ov = mesh_to_ovoxel(v, f, res)
    mv, mf = ovoxel_to_mesh(ov)
    d = hausdorff_distance(v, f, mv.numpy(), mf.numpy(), samples=60_000)
    assert d.hausdorff * res <= 0.05, d
    assert d.mean * res <= 0.005, d
    assert boundary_and_nonmanifold_edges(mf.numpy()) == (0, 0)
    assert mf.shape[0] == 2 * int(ov.flags.sum())          # #quads == #flags
    assert float(ov.dual_vertices.min()) >= 0.0 and float(ov.dual_vertices.max()) <= 1.0


def _grid_cube(n: int):
    """Cube [-1, 1]³ with an n×n quad grid on each face, welded."""
    t = np.linspace(-1, 1, n + 1)
    uu, vv = np.meshgrid(t, t, indexing="ij")
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((n + 1, n + 1, 3))
            p[..., axis] = sign
            p[..., (axis + 1) % 3] = uu
            p[..., (axis + 2) % 3] = vv
            base = sum(len(x) for x in verts)
            idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1) + base
            a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            q = np.stack([a, b, c, d], -1).reshape(-1, 4)
            tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
            faces.append(tri if sign > 0 else tri[:, ::-1])
            verts.append(p.reshape(-1, 3))
    m = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=True)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_axis_aligned_cube_keeps_sharp_corners():
    v, f = _grid_cube(8)
    v = v * SCALE
    ov = mesh_to_ovoxel(v, f, 32)
    mv, mf = ovoxel_to_mesh(ov)
    d = hausdorff_distance(v, f, mv.numpy(), mf.numpy(), samples=60_000)
    assert d.hausdorff * 32 <= 0.05, d
    # each of the 8 cube corners is reproduced by a dual vertex
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * SCALE
    nearest = np.min(np.linalg.norm(mv.numpy()[:, None] - corners[None], axis=2), axis=0) * 32
    assert nearest.max() <= 0.05, nearest


def test_rotated_cube():
    v, f = _grid_cube(8)
    rot = trimesh.transformations.rotation_matrix(0.3, [1, 2, 3])[:3, :3]
    v, _, _ = normalize_vertices(v @ rot.T)
    ov = mesh_to_ovoxel(v, f, 64)
    mv, mf = ovoxel_to_mesh(ov)
    d = hausdorff_distance(v, f, mv.numpy(), mf.numpy(), samples=60_000)
    assert d.hausdorff * 64 <= 0.25, d


def test_nested_spheres_give_two_components():
    v1, f1 = icosphere(1.0, 4)
    v2, f2 = icosphere(0.5, 4)
    v = np.concatenate([v1, v2])
    f = np.concatenate([f1, f2 + len(v1)])
    ov = mesh_to_ovoxel(v, f, 64)
    mv, mf = ovoxel_to_mesh(ov)
    m = trimesh.Trimesh(mv.numpy(), mf.numpy(), process=False)
    m.remove_unreferenced_vertices()
    assert len(m.split(only_watertight=False)) == 2
    d = hausdorff_distance(v, f, mv.numpy(), mf.numpy(), samples=60_000)
    assert d.hausdorff * 64 <= 0.05, d


def _rim_error(v, f, res, boundary_weight):
    ov = mesh_to_ovoxel(v, f, res, boundary_weight=boundary_weight)
    mv, mf = ovoxel_to_mesh(ov)
    mv, mf = mv.numpy(), mf.numpy()
    e = np.sort(mf[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    rim_vertices = np.unique(uniq[cnt == 1])
    # distance to the true rim: the input's boundary polyline (degenerate "triangles" = segments)
    be = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    ub, cb = np.unique(be, axis=0, return_counts=True)
    seg = ub[cb == 1]
    d = point_mesh_distance(mv[rim_vertices], v, np.stack([seg[:, 0], seg[:, 1], seg[:, 1]], axis=1))
    return len(rim_vertices), float(d.max() * res)


def test_open_hemisphere_keeps_its_rim():
    v, f = icosphere(1.0, 5)
    keep = (v[f][:, :, 2] >= -1e-9).all(axis=1)
    f = f[keep]
    used, inv = np.unique(f, return_inverse=True)
    v, f = v[used], inv.reshape(-1, 3)
    n_rim, err = _rim_error(v, f, 64, 0.2)
    assert n_rim > 100                          # the boundary survives
    assert err <= 0.15, err
    _, err_no_boundary_term = _rim_error(v, f, 64, 0.0)
    assert err_no_boundary_term > 2 * err       # the boundary term is what keeps the rim


def test_flipping_winding_gives_identical_ovoxel(sphere):
    v, f = sphere
    a = mesh_to_ovoxel(v, f, 128)
    b = mesh_to_ovoxel(v, f[:, ::-1].copy(), 128)
    assert torch.equal(a.coords, b.coords)      # same set and order
    assert torch.equal(a.flags, b.flags)
    assert torch.equal(a.dual_vertices, b.dual_vertices)
    # any other vertex order of the faces too (rotations and reflections per face, mixed)
    rng = np.random.default_rng(0)
    perms = np.array([[0, 1, 2], [1, 2, 0], [2, 0, 1], [0, 2, 1], [2, 1, 0], [1, 0, 2]])
    f_mixed = np.take_along_axis(f, perms[rng.integers(0, 6, len(f))], axis=1)
    c = mesh_to_ovoxel(v, f_mixed, 128)
    assert torch.equal(a.coords, c.coords) and torch.equal(a.flags, c.flags)
    assert torch.equal(a.dual_vertices, c.dual_vertices)


def test_face_weight_value_is_ignored(sphere):
    v, f = sphere
    a = mesh_to_ovoxel(v, f, 64, face_weight=1.0)
    b = mesh_to_ovoxel(v, f, 64, face_weight=5.0)
    assert torch.equal(a.dual_vertices, b.dual_vertices)
    c = mesh_to_ovoxel(v, f, 64, face_weight=0.0)
    assert not torch.equal(a.dual_vertices, c.dual_vertices)


def test_unwelded_sphere(sphere):
    v, f = sphere
    soup_v = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    ov = mesh_to_ovoxel(soup_v, soup_f, 64)
    assert torch.equal(ov.coords, mesh_to_ovoxel(v, f, 64).coords)   # same triangles, same voxels
    mv, mf = ovoxel_to_mesh(ov)
    d = hausdorff_distance(v, f, mv.numpy(), mf.numpy(), samples=60_000)
    assert d.hausdorff * 64 <= 0.05, d


def test_accepts_torch_and_numpy_identically(sphere):
    v, f = sphere
    a = mesh_to_ovoxel(v, f, 32)
    b = mesh_to_ovoxel(torch.from_numpy(v), torch.from_numpy(f), 32)
    assert torch.equal(a.coords, b.coords) and torch.equal(a.dual_vertices, b.dual_vertices)


def test_geometry_outside_the_box_is_clipped_not_fatal(sphere):
    v, f = sphere
    ov = mesh_to_ovoxel(v * 1.6, f, 32)                    # radius 0.8: partly outside the aabb
    assert ov.num_voxels > 0
    assert int(ov.coords.min()) >= 0 and int(ov.coords.max()) < 32
    far = mesh_to_ovoxel(v * 1e30, f, 32)                  # absurd coordinates: no crash, nothing inside
    assert far.num_voxels == 0


@pytest.mark.parametrize("make, error, pattern", [
    (lambda v, f: (v[:, :2], f), MeshInputError, "shape"),
    (lambda v, f: (v, f[:, :2]), MeshInputError, "triangles"),
    (lambda v, f: (v, f.astype(np.float64)), MeshInputError, "integer"),
    (lambda v, f: (v[:0], f), EmptyMeshError, "no vertices"),
    (lambda v, f: (v, f[:0]), EmptyMeshError, "no faces"),
    (lambda v, f: (np.where(np.arange(len(v))[:, None] == 7, np.nan, v), f), NonFiniteVerticesError, "NaN"),
    (lambda v, f: (np.where(np.arange(len(v))[:, None] == 3, np.inf, v), f), NonFiniteVerticesError, "index 3"),
    (lambda v, f: (v, np.where(f == f.max(), 10 ** 9, f)), FaceIndexError, "range"),
    (lambda v, f: (v, np.where(f == 0, -1, f)), FaceIndexError, "range"),
])
def test_bad_mesh_input_raises_specific_errors(make, error, pattern):
    v, f = icosphere(subdivisions=2)
    bv, bf = make(v, f)
    with pytest.raises(error, match=pattern):
        mesh_to_ovoxel(bv, bf, 32)


def test_mesh_arrays_errors_name_the_mesh():
    v = np.zeros((3, 3))
    f = np.array([[0, 1, 2]])
    check_mesh_arrays(v, f, name="a.obj")
    with pytest.raises(EmptyMeshError, match="a.obj: empty"):
        check_mesh_arrays(np.zeros((0, 3)), np.zeros((0, 3), int), name="a.obj")
    bad = v.copy()
    bad[1, 2] = np.nan
    with pytest.raises(NonFiniteVerticesError, match="a.obj: .*non-finite"):
        check_mesh_arrays(bad, f, name="a.obj")
    with pytest.raises(FaceIndexError, match="a.obj: .*out of range"):
        check_mesh_arrays(v, f + 1, name="a.obj")


def test_bad_parameters():
    v, f = icosphere(subdivisions=2)
    with pytest.raises(ValueError, match="resolution"):
        mesh_to_ovoxel(v, f, 1)
    with pytest.raises(ValueError, match="resolution"):
        mesh_to_ovoxel(v, f, 32.0)
    with pytest.raises(ValueError, match="cube"):
        mesh_to_ovoxel(v, f, 32, aabb=((0, 0, 0), (1, 2, 1)))
    with pytest.raises(ValueError, match="aabb"):
        mesh_to_ovoxel(v, f, 32, aabb=((0, 0, 0), (0, 1, 1)))
    with pytest.raises(ValueError, match="boundary_weight"):
        mesh_to_ovoxel(v, f, 32, boundary_weight=-1)


@pytest.mark.parametrize("name", ["bunny", "Duck", "fandisk", "soup"])
def test_dual_vertices_agree_with_official_float32_precision(mesh_files, name):
    # the default mode (canonical face vertex order, float64 interior solves) vs the bit-exact emulation
    # of the official arithmetic: acceptance is 0.01 voxel at the 99th percentile (soup: unwelded triangles)
    asset = load_asset(mesh_files[name])
    ours = mesh_to_ovoxel(asset.vertices, asset.faces, 256)
    official = mesh_to_ovoxel(asset.vertices, asset.faces, 256, emulate_official_precision=True)
    assert torch.equal(ours.coords, official.coords) and torch.equal(ours.flags, official.flags)
    d = (ours.dual_vertices - official.dual_vertices).norm(dim=1)
    assert float(d.mean()) <= 0.005 and float(d.quantile(0.99)) <= 0.01, (float(d.mean()), float(d.quantile(0.99)))


def test_slab_parallel_conversion_is_bitwise_the_serial_one(mesh_files):
    import numba

    asset = load_asset(mesh_files["bunny"])
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        serial = mesh_to_ovoxel(asset.vertices, asset.faces, 256)
        numba.set_num_threads(max(2, old))
        parallel = mesh_to_ovoxel(asset.vertices, asset.faces, 256)
    finally:
        numba.set_num_threads(old)
    assert torch.equal(serial.coords, parallel.coords)          # same first-touch order
    assert torch.equal(serial.flags, parallel.flags)
    assert torch.equal(serial.dual_vertices, parallel.dual_vertices)
