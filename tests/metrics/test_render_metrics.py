"""Normal-map and material-map metrics from the evaluation views."""

from __future__ import annotations

import pytest
import torch

from trellis2.metrics import (
    MaterialMapMetric,
    NormalMapMetric,
    eval_views,
    normal_images,
    psnr,
    textured_material_images,
    voxel_material_images,
)

from .analytic_meshes import sphere

RES = 64


def test_eval_views_are_the_papers_cameras():
    cams = eval_views(RES)
    assert len(cams) == 4
    torch.testing.assert_close(cams.position.norm(dim=-1), torch.full((4,), 10.0))
    pitch = torch.rad2deg(torch.asin(cams.position[:, 2] / 10.0))
    torch.testing.assert_close(pitch, torch.full((4,), 30.0), atol=1e-4, rtol=0)


def test_normal_images_of_a_sphere_face_the_viewer():
    img = normal_images(sphere(0.4), resolution=RES)
    assert img.shape == (4, 3, RES, RES)
    centre = img[:, :, RES // 2, RES // 2]
    # camera-space normal at the silhouette centre points back at the camera: (0, 0, -1) → (0.5, 0.5, 0)
    torch.testing.assert_close(centre, torch.tensor([0.5, 0.5, 0.0]).expand(4, 3), atol=0.02, rtol=0)
    assert img[:, :, 0, 0].abs().max() == 0  # black background


def test_raycast_and_rasterizer_normal_images_agree():
    m = sphere(0.35, center=(0.05, -0.03, 0.02))
    a = normal_images(m, resolution=RES, backend="raycast")
    b = normal_images(m, resolution=RES, backend="torch")
    assert (psnr(a, b) > 35).all()


def test_normal_map_metric_separates_identical_and_different_meshes():
    calls = []

    def fake_lpips(x, y):
        calls.append(tuple(x.shape))
        return (x - y).abs().mean(dim=(1, 2, 3))

    fine, coarse = sphere(0.4, 4), sphere(0.4, 1)
    metric = NormalMapMetric(resolution=RES, lpips_fn=fake_lpips)
    metric.update(fine, fine)
    same = metric.compute()
    assert same["normal_psnr"].item() == 100.0 and same["normal_lpips"].item() == 0.0
    metric.reset()
    metric.update(coarse, fine)
    diff = metric.compute()
    assert diff["normal_psnr"].item() < 35 and diff["normal_lpips"].item() > 0
    assert calls == [(4, 3, RES, RES)] * 2
    no_lpips = NormalMapMetric(resolution=RES, lpips="off")
    no_lpips.update(coarse, fine)
    assert set(no_lpips.compute()) == {"normal_psnr"}


def _uniform_material():
    from trellis2.ovoxel import Material
    from trellis2.render.textured import TexturedMesh

    m = sphere(0.4, 3)
    textured = TexturedMesh(
        vertices=torch.tensor(m.vertices, dtype=torch.float32), faces=torch.tensor(m.faces),
        uvs=None, vertex_colors=None, face_material=torch.zeros(len(m.faces), dtype=torch.int64),
        materials=[Material(base_color_factor=[0.2, 0.5, 0.7, 1.0], metallic_factor=0.3, roughness_factor=0.6)],
    )
    coords = torch.stack(torch.meshgrid(*[torch.arange(16)] * 3, indexing="ij"), -1).reshape(-1, 3)
    attrs = torch.tensor([0.2, 0.5, 0.7, 0.3, 0.6, 1.0]).expand(len(coords), 6)
    return m, textured, coords, attrs


def test_voxel_and_textured_material_images_agree_on_a_uniform_material():
    m, textured, coords, attrs = _uniform_material()
    vox = voxel_material_images(m.vertices, m.faces, coords, attrs, 16, image_size=RES)
    tex = textured_material_images(textured, image_size=RES)
    centre = vox["base_color"][:, :, RES // 2, RES // 2]
    torch.testing.assert_close(centre, torch.tensor([0.2, 0.5, 0.7]).expand(4, 3), atol=1e-4, rtol=0)
    torch.testing.assert_close(vox["mra"][:, :, RES // 2, RES // 2], torch.tensor([0.3, 0.6, 1.0]).expand(4, 3), atol=1e-4, rtol=0)
    metric = MaterialMapMetric(lpips="off")
    metric.update(vox, tex)
    out = metric.compute()
    # same geometry, same material, same lights, through two render paths
    assert out["base_color_psnr"] > 60 and out["mra_psnr"] > 60 and out["shaded_psnr"] > 60
    other = dict(vox, base_color=vox["base_color"].flip(1))  # swap colour channels
    metric.reset()
    metric.update(other, tex)
    assert metric.compute()["base_color_psnr"] < 20


def test_lpips_loader_wraps_the_renderers_lpips_per_image():
    from trellis2.metrics import load_lpips_distance

    fn = load_lpips_distance(pretrained=False)  # random VGG trunk: only the plumbing is checked here
    a, b = torch.rand(3, 3, 64, 64), torch.rand(3, 3, 64, 64)
    d = fn(a, b)
    assert d.shape == (3,) and (d > 0).all()
    torch.testing.assert_close(fn(a, a), torch.zeros(3), atol=1e-6, rtol=0)
    metric = NormalMapMetric(resolution=RES, lpips="random")
    metric.update(sphere(0.3, 1), sphere(0.3, 3))
    assert set(metric.compute()) == {"normal_psnr", "normal_lpips"}


def test_missing_vgg_weights_fail_loudly_or_switch_lpips_off(tmp_path, monkeypatch):
    from trellis2.metrics import load_lpips_distance

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))  # an empty torch hub cache
    monkeypatch.delenv("TRELLIS2_LPIPS_VGG", raising=False)
    with pytest.raises(FileNotFoundError, match="vgg16"):
        load_lpips_distance(pretrained=True)
    with pytest.warns(UserWarning, match="LPIPS disabled"):
        metric = NormalMapMetric(resolution=RES, lpips="auto")
    assert metric.keys == ("normal_psnr",)
