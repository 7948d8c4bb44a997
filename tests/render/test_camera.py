from __future__ import annotations

import math

import pytest
import torch
from scipy import stats

from trellis2.render import (
    Camera,
    eval_cameras,
    framed_eval_cameras,
    look_at_extrinsics,
    sample_training_cameras,
    sphere_cameras,
    sphere_directions,
)

N = 4000


@pytest.fixture(scope="module")
def training_cams():
    return sample_training_cameras(N, torch.Generator().manual_seed(0), resolution=64, dtype=torch.float64)


def test_training_radius_inverse_square_uniform(training_cams):
    r = training_cams.position.norm(dim=-1)
    assert float(r.min()) >= 2.0 - 1e-9 and float(r.max()) <= 100.0 + 1e-9
    k = 1.0 / r**2  # must be U(1/100², 1/2²)
    lo, hi = 1e-4, 0.25
    p = stats.kstest(((k - lo) / (hi - lo)).numpy(), "uniform").pvalue
    assert p > 1e-3
    # the median radius of that distribution is 1/sqrt(mean of the bounds) ≈ 2.83
    assert abs(float(r.median()) - 1 / math.sqrt((lo + hi) / 2)) < 0.1


def test_training_fov_near_far(training_cams):
    r = training_cams.position.norm(dim=-1)
    assert torch.allclose(training_cams.fov_x, 2 * torch.asin(0.5 / r), atol=1e-9)
    assert torch.allclose(training_cams.fov_y, training_cams.fov_x, atol=1e-12)
    near, far = training_cams.near, training_cams.far
    assert torch.all(near >= r - 1 - 1e-9) and torch.all(near <= r + 1e-9)
    assert stats.kstest((near - (r - 1)).numpy(), "uniform").pvalue > 1e-3
    assert torch.allclose(far, near + 2)


def test_training_directions_uniform_and_looking_at_origin(training_cams):
    pos = training_cams.position
    d = pos / pos.norm(dim=-1, keepdim=True)
    # uniform on the sphere: each coordinate is U(-1, 1) (Archimedes)
    for axis in range(3):
        assert stats.kstest(((d[:, axis] + 1) / 2).numpy(), "uniform").pvalue > 1e-3
    # the origin is at the image centre, at depth r
    uv, z = training_cams.project(torch.zeros(N, 1, 3, dtype=torch.float64))
    assert torch.allclose(uv[:, 0], torch.tensor([32.0, 32.0], dtype=torch.float64).expand(N, 2), atol=1e-9)
    assert torch.allclose(z[:, 0], pos.norm(dim=-1), atol=1e-9)
    # up is +z: the camera x axis is horizontal and image "up" (-y) points to +z
    rot = training_cams.rotation
    assert torch.allclose(rot[:, 0, 2], torch.zeros(N, dtype=torch.float64), atol=1e-9)
    assert torch.all(-rot[:, 1, 2] >= -1e-9)


def test_training_cameras_reproducible_and_validated():
    a = sample_training_cameras(5, torch.Generator().manual_seed(3))
    b = sample_training_cameras(5, torch.Generator().manual_seed(3))
    assert torch.equal(a.extrinsics, b.extrinsics) and torch.equal(a.near, b.near)
    with pytest.raises(ValueError):
        sample_training_cameras(0)
    with pytest.raises(ValueError):
        sample_training_cameras(3, r_min=0.5)


def test_eval_cameras_poses():
    cams = eval_cameras(512, dtype=torch.float64)
    assert len(cams) == 4
    pos = cams.position
    assert torch.allclose(pos.norm(dim=-1), torch.full((4,), 10.0, dtype=torch.float64))
    pitch = torch.rad2deg(torch.asin(pos[:, 2] / 10.0))
    assert torch.allclose(pitch, torch.full((4,), 30.0, dtype=torch.float64), atol=1e-9)
    yaw = torch.rad2deg(torch.atan2(pos[:, 0], pos[:, 1])) % 360  # official: eye = r (sin yaw, cos yaw, ·)
    assert torch.allclose(yaw, torch.tensor([30.0, 120.0, 210.0, 300.0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(torch.rad2deg(cams.fov_x), torch.full((4,), 6.0, dtype=torch.float64))
    uv, _ = cams.project(torch.zeros(4, 1, 3, dtype=torch.float64))
    assert torch.allclose(uv[:, 0], torch.full((4, 2), 256.0, dtype=torch.float64), atol=1e-9)


@pytest.mark.parametrize("lo, hi", [((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5)), ((2.0, -3.0, 0.5), (2.4, -1.0, 4.0)),
                                    ((-30.0, -30.0, 0.0), (30.0, 30.0, 12.0))])
def test_framed_eval_cameras_keep_the_whole_box_inside_every_view(lo, hi):
    lo, hi = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
    corners = torch.stack([torch.where(torch.tensor([(i >> k) & 1 for k in range(3)]).bool(), hi, lo)
                           for i in range(8)])
    cams = framed_eval_cameras(corners, 64, dtype=torch.float64)
    fixed = eval_cameras(64, dtype=torch.float64)
    uv, depth = cams.project(corners.expand(4, 8, 3))
    assert bool((uv > 0).all() and (uv < 64).all()), uv  # no corner outside a tile
    assert bool((depth > cams.near.reshape(-1, 1)).all() and (depth < cams.far.reshape(-1, 1)).all())
    spread = (uv.amax(dim=1) - uv.amin(dim=1)).amax(dim=-1)
    assert bool((spread > 0.5 * 64).all()), spread  # and the box fills a good part of each view
    # the evaluation directions and field of view, aimed at the box's centre
    centre = (lo + hi) / 2
    assert torch.allclose(torch.nn.functional.normalize(cams.position - centre, dim=-1),
                          torch.nn.functional.normalize(fixed.position, dim=-1), atol=1e-9)
    assert torch.allclose(cams.fov_x, fixed.fov_x)
    centre_uv, _ = cams.project(centre.expand(4, 1, 3))
    assert torch.allclose(centre_uv[:, 0], torch.full((4, 2), 32.0, dtype=torch.float64), atol=1e-6)


@pytest.mark.parametrize("method", ["hammersley", "fibonacci"])
def test_sphere_directions_cover_sphere(method):
    d = sphere_directions(256, method)
    assert torch.allclose(d.norm(dim=-1), torch.ones(256, dtype=torch.float64))
    assert d.mean(0).norm() < 0.02
    # every point of a fine test grid is within ~15° of some direction
    test = sphere_directions(2000, "fibonacci")
    nearest = (test @ d.t()).max(dim=1).values
    assert float(torch.rad2deg(torch.acos(nearest.clamp(-1, 1))).max()) < 15.0


def test_sphere_cameras_radius_and_fov_distributions():
    g = torch.Generator().manual_seed(1)
    cams = sphere_cameras(3000, g, dtype=torch.float64)
    fov = cams.fov_x
    r = cams.position.norm(dim=-1)
    assert torch.allclose(r, (math.sqrt(3) / 2) / torch.sin(fov / 2), atol=1e-9)
    assert float(torch.rad2deg(fov).min()) >= 10 - 1e-9 and float(torch.rad2deg(fov).max()) <= 70 + 1e-9
    # official: 1/r² uniform between the radii of the FoV bounds
    r_lo, r_hi = (math.sqrt(3) / 2) / math.sin(math.radians(35)), (math.sqrt(3) / 2) / math.sin(math.radians(5))
    k = 1 / r**2
    assert stats.kstest(((k - 1 / r_hi**2) / (1 / r_lo**2 - 1 / r_hi**2)).numpy(), "uniform").pvalue > 1e-3
    cams_u = sphere_cameras(3000, g, fov_distribution="uniform", dtype=torch.float64)
    fu = torch.rad2deg(cams_u.fov_x)
    assert stats.kstest(((fu - 10) / 60).numpy(), "uniform").pvalue > 1e-3
    assert torch.all(cams_u.near > 0)
    fixed = sphere_cameras(8, fov_deg=40.0)
    assert torch.allclose(torch.rad2deg(fixed.fov_x), torch.full((8,), 40.0), atol=1e-4)


def test_pixel_rays_hit_pixel_centres():
    cams = sample_training_cameras(3, torch.Generator().manual_seed(2), resolution=16, dtype=torch.float64)
    o, d = cams.pixel_rays()
    pts = o + 3.0 * d  # any point along a ray projects to that ray's pixel centre
    uv, z = cams.project(pts.reshape(3, -1, 3))
    j = torch.arange(16, dtype=torch.float64) + 0.5
    expect = torch.stack(torch.meshgrid(j, j, indexing="xy"), dim=-1).reshape(-1, 2)
    assert torch.allclose(uv, expect.expand(3, -1, -1), atol=1e-8)
    assert torch.all(z > 0)
    # un-normalised rays have unit camera z, so the ray parameter is depth
    o2, d2 = cams.pixel_rays(normalize=False)
    _, z2 = cams.project((o2 + 2.5 * d2).reshape(3, -1, 3))
    assert torch.allclose(z2, torch.full_like(z2, 2.5), atol=1e-9)


def test_camera_batching_resizing_and_validation():
    cams = eval_cameras(64)
    assert len(cams[1:3]) == 2 and len(cams[0]) == 1 and len(cams[-1]) == 1
    assert torch.equal(cams[-1].extrinsics, cams.extrinsics[3:])
    both = Camera.cat([cams[0], cams[2]])
    assert torch.equal(both.extrinsics, cams.extrinsics[[0, 2]])
    big = cams.resized(128, 96)
    assert (big.width, big.height) == (128, 96)
    assert torch.allclose(big.fov_x, cams.fov_x)
    assert torch.allclose(big.intrinsics[:, :2, 2], torch.tensor([64.0, 48.0]).expand(4, 2))
    with pytest.raises(ValueError):
        Camera(torch.eye(4), torch.eye(3), near=0.0, far=1.0, width=8, height=8)
    with pytest.raises(ValueError):
        Camera(torch.eye(4), torch.eye(3), near=2.0, far=1.0, width=8, height=8)
    with pytest.raises(ValueError):
        Camera(torch.eye(3), torch.eye(3), near=1.0, far=2.0, width=8, height=8)
    with pytest.raises(ValueError):
        Camera.cat([cams[0], big[0]])


def test_look_at_is_orthonormal_opencv_and_handles_poles():
    eye = torch.tensor([[0.0, -5.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, -2.0]], dtype=torch.float64)
    ext = look_at_extrinsics(eye)
    rot = ext[:, :3, :3]
    assert torch.allclose(rot @ rot.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    assert torch.allclose(torch.det(rot), torch.ones(3, dtype=torch.float64))
    # camera at -y looking at the origin: forward = +y, right = +x, down = -z (OpenCV)
    assert torch.allclose(rot[0], torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64))
    # the origin maps to camera (0, 0, |eye|)
    cam_origin = ext[:, :3, 3]
    assert torch.allclose(cam_origin, torch.stack([torch.zeros(3), torch.zeros(3), eye.norm(dim=-1)], 1).double())
