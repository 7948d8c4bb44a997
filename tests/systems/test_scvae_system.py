"""SC-VAE systems: losses, weights, official-weight init, stage-2 warnings, material render losses."""

from __future__ import annotations

import math

import pytest
import torch

from trellis2 import sparse as sp
from trellis2.models.presets import preset_kwargs
from trellis2.systems.scvae import MaterialVAE, ShapeVAE

RES = 32
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def shell(res: int = RES, batch: int = 2) -> torch.Tensor:
    ax = torch.arange(res)
    xyz = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    out = []
    for b in range(batch):
        d = ((xyz.float() + 0.5 - res / 2) ** 2).sum(-1).sqrt()
        sel = xyz[(d - res * (0.3 + 0.05 * b)).abs() < 0.8]
        out.append(torch.cat([torch.full((len(sel), 1), b), sel], 1))
    return torch.cat(out).to(torch.int32)


def shape_batch(seed: int = 0, batch: int = 2) -> dict:
    g = torch.Generator().manual_seed(seed)
    c = shell(RES, batch)
    feats = torch.cat([torch.rand(len(c), 3, generator=g), (torch.rand(len(c), 3, generator=g) > 0.7).float()], 1)
    return {"shape": sp.SparseTensor(feats, c), "keys": [f"s{i}" for i in range(batch)]}


def model_cfg(decoder: str) -> dict:
    enc = {"name": "scvae_encoder", **preset_kwargs("scvae_encoder", "tiny")}
    part = "shape_decoder" if decoder == "scvae_shape_decoder" else "material_decoder"
    dec = {"name": decoder, **preset_kwargs("scvae_" + part, "tiny")}
    if decoder == "scvae_shape_decoder":
        dec["resolution"] = RES
    return {"encoder": enc, "decoder": dec}


def test_shape_stage1_losses_and_gradients():
    torch.manual_seed(0)
    system = ShapeVAE(model_cfg("scvae_shape_decoder"))
    terms = system.compute_losses(shape_batch(), train=True)
    assert {"vertex", "flag", "kl", "loss"} <= set(terms) and sum(k.startswith("subdiv") for k in terms) == 4
    w = system.loss_weights
    expected = (w["vertex"] * terms["vertex"] + w["flag"] * terms["flag"] + w["kl"] * terms["kl"]
                + w["subdivision"] * sum(terms[f"subdiv{i}"] for i in range(4)))
    torch.testing.assert_close(terms["loss"], expected)
    terms["loss"].backward()
    # conv1 of a resampling block gets no gradient at step 0: its conv2 is zero-initialised (official).
    for name in ("encoder.input_layer.weight", "encoder.blocks.0.0.conv2.weight", "decoder.blocks.0.1.to_subdiv.weight",
                 "decoder.output_layer.weight", "decoder.from_latent.weight"):
        grad = dict(system.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name


def test_loss_weights_are_applied_and_validated():
    system = ShapeVAE(model_cfg("scvae_shape_decoder"), loss={"vertex": 0.0, "flag": 0.0, "subdivision": 0.0, "kl": 1.0})
    terms = system.compute_losses(shape_batch(), train=False)
    torch.testing.assert_close(terms["loss"], terms["kl"])
    with pytest.raises(ValueError, match="unknown keys"):
        ShapeVAE(model_cfg("scvae_shape_decoder"), loss={"vertices": 1.0})
    with pytest.raises(ValueError, match="model.decoder.name"):
        ShapeVAE(model_cfg("scvae_material_decoder"))


def test_material_fit_of_the_posterior_mean_decodes_the_mean_in_training():
    """``sample_posterior=False`` (the tiny generator's material recipe) decodes the posterior mean in training:
    the training loss is the evaluation loss; by default training decodes a posterior sample."""
    g = torch.Generator().manual_seed(0)
    c = shell(RES, 2)
    batch = {"material": sp.SparseTensor(torch.rand(len(c), 6, generator=g) * 2 - 1, c), "keys": ["a", "b"]}
    torch.manual_seed(0)
    sampled = MaterialVAE(model_cfg("scvae_material_decoder"))
    torch.manual_seed(0)
    mean = MaterialVAE(model_cfg("scvae_material_decoder"), sample_posterior=False)
    with torch.no_grad():
        eval_loss = sampled.compute_losses(batch, train=False)["l1"]
        torch.testing.assert_close(mean.compute_losses(batch, train=False)["l1"], eval_loss)  # same weights
        torch.testing.assert_close(mean.compute_losses(batch, train=True)["l1"], eval_loss)
        assert not torch.allclose(sampled.compute_losses(batch, train=True)["l1"], eval_loss)


def test_shape_fit_of_the_posterior_mean_decodes_the_mean_in_training():
    """The same switch on the shape SC-VAE (the slat flow overfit test's recipe): training on the mean gives
    the evaluation losses; by default training decodes a posterior sample."""
    batch = shape_batch()
    torch.manual_seed(0)
    sampled = ShapeVAE(model_cfg("scvae_shape_decoder"))
    torch.manual_seed(0)
    mean = ShapeVAE(model_cfg("scvae_shape_decoder"), sample_posterior=False)
    with torch.no_grad():
        eval_terms = sampled.compute_losses(batch, train=False)
        for term in ("vertex", "flag", "subdiv0"):
            torch.testing.assert_close(mean.compute_losses(batch, train=True)[term], eval_terms[term])
        assert not torch.allclose(sampled.compute_losses(batch, train=True)["vertex"], eval_terms["vertex"])


def test_validation_metrics_are_in_range():
    system = ShapeVAE(model_cfg("scvae_shape_decoder")).eval()
    with torch.no_grad():
        m = system.validation_metrics(shape_batch())
    for k in ("flag_acc", "subdiv_acc", "structure_iou"):
        assert 0.0 <= float(m[k]) <= 1.0, k


def test_init_from_official_per_network_files(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(1)
    src = ShapeVAE(model_cfg("scvae_shape_decoder"))
    enc_file, dec_file = tmp_path / "shape_enc.safetensors", tmp_path / "shape_dec.safetensors"
    save_file({k: v.half().contiguous() for k, v in src.encoder.state_dict().items()}, str(enc_file))
    save_file({k: v.half().contiguous() for k, v in src.decoder.state_dict().items()}, str(dec_file))
    for source in ([str(enc_file), str(dec_file)], {"encoder": str(enc_file), "decoder": str(dec_file)}):
        torch.manual_seed(2)
        dst = ShapeVAE(model_cfg("scvae_shape_decoder"))
        report = dst.load_initial_weights(source)
        assert not report.mismatched and not report.unexpected
        for (k, a), b in zip(dst.state_dict().items(), src.state_dict().values()):
            torch.testing.assert_close(a, b.half().float(), msg=k)
        assert dst.init_source is not None and not dst.warn_if_uninitialised()


def test_stage2_without_init_from_warns():
    system = ShapeVAE(model_cfg("scvae_shape_decoder"), expect_init_from=True)
    with pytest.warns(UserWarning, match="training from scratch"):
        assert system.warn_if_uninitialised()
    assert not system.warn_if_uninitialised(resuming=True)


def _sphere_material_batch(res: int = RES):
    import trimesh

    mesh = trimesh.creation.icosphere(3, radius=0.35)
    pts, _ = trimesh.sample.sample_surface_even(mesh, 40000, seed=0)
    ijk = torch.unique(torch.from_numpy(((pts + 0.5) * res).astype("int64")).clamp(0, res - 1), dim=0)
    c = torch.cat([torch.zeros(len(ijk), 1, dtype=torch.int64), ijk], 1).to(torch.int32)
    centre = (ijk.float() + 0.5) / res - 0.5
    # smooth colour pattern, metallic/roughness/alpha varying by height
    base = torch.stack([torch.sin(6 * centre[:, 0]), torch.cos(5 * centre[:, 1]), centre[:, 2] * 2], 1).clamp(-1, 1)
    mra = torch.stack([centre[:, 2] * 2, -centre[:, 0] * 2, torch.full_like(centre[:, 0], 1.0)], 1).clamp(-1, 1)
    feats = torch.cat([base, mra], 1)
    x = sp.SparseTensor(feats, c)
    mesh_dict = {"vertices": torch.from_numpy(mesh.vertices).float(), "faces": torch.from_numpy(mesh.faces).long()}
    return {"material": x, "shape": x.replace(torch.zeros(len(c), 6)), "meshes": [mesh_dict], "keys": ["sphere"]}


def test_material_stage2_render_terms_with_lpips():
    render = {"resolution": 32, "lpips_pretrained": False}
    system = MaterialVAE(model_cfg("scvae_material_decoder"), render=render, resolution=RES)
    terms = system.compute_losses(_sphere_material_batch(), train=True)
    for name in ("base_color", "mra"):
        for part in ("l1", "ssim", "lpips"):
            assert torch.isfinite(terms[f"render_{name}_{part}"])
    w = system.render_cfg
    expected = w["weight"] * sum(w["ssim"] * terms[f"render_{n}_ssim"] + w["lpips"] * terms[f"render_{n}_lpips"] for n in ("base_color", "mra"))
    torch.testing.assert_close(terms["loss"], system.loss_weights["l1"] * terms["l1"] + system.loss_weights["kl"] * terms["kl"] + expected)
    terms["loss"].backward()
    assert system.decoder.output_layer.weight.grad.abs().sum() > 0


@pytest.mark.slow
def test_material_stage2_lowers_render_losses():
    torch.manual_seed(0)
    # LPIPS (random trunk here) is covered above; leave it out of the optimisation to keep this short
    render = {"resolution": 32, "lpips": 0.0, "l1": 1.0, "r_min": 2.0, "r_max": 2.5}
    system = MaterialVAE(model_cfg("scvae_material_decoder"), render=render, resolution=RES)
    batch = _sphere_material_batch()
    opt = torch.optim.Adam(system.parameters(), lr=3e-3)
    history = []
    for step in range(10):
        terms = system.compute_losses(batch, train=True)
        render_total = sum(v.detach() for k, v in terms.items() if k.startswith("render_"))
        history.append(float(render_total))
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    assert all(math.isfinite(h) for h in history)
    first, last = sum(history[:3]) / 3, sum(history[-3:]) / 3
    print(f"material stage-2 render loss {first:.3f} -> {last:.3f}")
    assert last < 0.7 * first, history


def _sphere_shape_batch(res: int = RES):
    import trimesh

    from trellis2.ovoxel import mesh_to_ovoxel

    mesh = trimesh.creation.icosphere(2, radius=0.35)
    ov = mesh_to_ovoxel(mesh.vertices, mesh.faces, res)
    c = torch.cat([torch.zeros(len(ov.coords), 1, dtype=torch.int32), ov.coords.to(torch.int32)], 1)
    feats = torch.cat([ov.dual_vertices.float(), ov.flags.float()], 1)
    mesh_dict = {"vertices": torch.from_numpy(mesh.vertices).float(), "faces": torch.from_numpy(mesh.faces).long()}
    return {"shape": sp.SparseTensor(feats, c), "meshes": [mesh_dict], "keys": ["sphere"]}


def test_shape_stage2_render_terms():
    render = {"resolution": 32, "lpips_pretrained": False}
    system = ShapeVAE(model_cfg("scvae_shape_decoder"), render=render)
    terms = system.compute_losses(_sphere_shape_batch(), train=True)
    w = system.render_cfg
    for k in ("render_mask", "render_depth", "render_normal_l1", "render_normal_ssim", "render_normal_lpips"):
        assert torch.isfinite(terms[k]), k
    normal = terms["render_normal_l1"] + w["ssim"] * terms["render_normal_ssim"] + w["lpips"] * terms["render_normal_lpips"]
    render_total = w["mask"] * terms["render_mask"] + w["depth"] * terms["render_depth"] + w["normal"] * normal
    direct = terms["loss"] - render_total
    lw = system.loss_weights
    expected_direct = (lw["vertex"] * terms["vertex"] + lw["flag"] * terms["flag"] + lw["kl"] * terms["kl"]
                       + lw["subdivision"] * sum(terms[f"subdiv{i}"] for i in range(4)))
    torch.testing.assert_close(direct, expected_direct)
    terms["loss"].backward()
    # the render terms reach the vertex and split-weight head through the train-mode mesh
    assert system.decoder.output_layer.weight.grad[[0, 1, 2, 6]].abs().sum() > 0
    with pytest.raises(ValueError, match="with_mesh"):
        system.compute_losses({k: v for k, v in _sphere_shape_batch().items() if k != "meshes"}, train=True)


@pytest.mark.slow
def test_shape_stage2_lowers_render_losses():
    torch.manual_seed(0)
    render = {"resolution": 32, "lpips": 0.0, "r_min": 2.0, "r_max": 2.5}
    # render losses only: the test is about their gradients through the differentiable mesh
    system = ShapeVAE(model_cfg("scvae_shape_decoder"), render=render,
                      loss={"vertex": 0.0, "flag": 0.0, "subdivision": 0.0, "kl": 0.0})
    batch = _sphere_shape_batch()
    opt = torch.optim.Adam(system.parameters(), lr=3e-3)
    history = []
    for _ in range(10):
        terms = system.compute_losses(batch, train=True)
        history.append(float(terms["loss"].detach()))
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    assert all(math.isfinite(h) for h in history)
    print(f"shape stage-2 render loss {sum(history[:3]) / 3:.3f} -> {sum(history[-3:]) / 3:.3f}")
    assert sum(history[-3:]) / 3 < 0.8 * sum(history[:3]) / 3, history


def test_init_from_trellis2_checkpoint_and_foreign_keys(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(3)
    src = ShapeVAE(model_cfg("scvae_shape_decoder"))
    whole = tmp_path / "system.safetensors"
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(whole))
    dst = ShapeVAE(model_cfg("scvae_shape_decoder"))
    report = dst.load_initial_weights(str(whole))
    assert not report.missing and not report.unexpected
    torch.testing.assert_close(dst.decoder.output_layer.weight, src.decoder.output_layer.weight)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"model.layer.weight": torch.zeros(2, 2)}, str(foreign))
    with pytest.raises(ValueError, match="match none"):
        dst.load_initial_weights(str(foreign))


def test_material_render_target_from_mesh_materials():
    from trellis2.render import VoxelAttributes, sample_training_cameras
    from trellis2.systems.scvae import _render_material, _textured_mesh

    batch = _sphere_material_batch()
    mesh = dict(batch["meshes"][0])
    mesh["face_material"] = torch.zeros(len(mesh["faces"]), dtype=torch.long)
    mesh["materials"] = [{"base_color_factor": [0.2, 0.4, 0.6, 1.0], "metallic_factor": 0.7,
                          "roughness_factor": 0.3, "alpha_mode": "OPAQUE"}]
    verts, faces, textured = _textured_mesh(mesh, torch.device("cpu"))
    assert textured is not None
    cam = sample_training_cameras(1, torch.Generator().manual_seed(0), resolution=24, r_min=2.0, r_max=2.5)
    x = batch["material"]
    pred = VoxelAttributes(x.coords[:, 1:], x.feats * 0.5 + 0.5, RES)
    maps = _render_material(verts, faces, cam, 24, {"pred": pred}, textured, "torch")
    covered = maps["gt"][0, 5] > 0  # alpha = 1 on the surface, 0 on the background
    assert covered.sum() > 20
    expected = torch.tensor([0.2, 0.4, 0.6, 0.7, 0.3, 1.0])
    torch.testing.assert_close(maps["gt"][0][:, covered].T, expected.expand(int(covered.sum()), 6))
    # a textured material without UVs falls back to the voxel attributes
    mesh["materials"][0]["base_color_texture"] = torch.zeros(4, 4, 4, dtype=torch.uint8)
    assert _textured_mesh(mesh, torch.device("cpu"))[2] is None


def test_material_render_target_reads_per_corner_uvs():
    """Shards store UVs per face corner: a two-colour texture split at u = 0.5 must reach the target maps
    through those corner UVs (faces on the left half of the texture red, the others blue)."""
    from trellis2.render import VoxelAttributes, sample_training_cameras
    from trellis2.systems.scvae import _render_material, _textured_mesh

    batch = _sphere_material_batch()
    mesh = dict(batch["meshes"][0])
    n_faces = len(mesh["faces"])
    left = torch.arange(n_faces) % 2 == 0
    u = torch.where(left, 0.25, 0.75)
    mesh["face_uvs"] = torch.stack([u, torch.full_like(u, 0.5)], -1)[:, None, :].expand(n_faces, 3, 2).clone()
    mesh["face_material"] = torch.zeros(n_faces, dtype=torch.long)
    texture = torch.zeros(8, 8, 4, dtype=torch.uint8)
    texture[..., 3] = 255
    texture[:, :4, 0] = 255  # u < 0.5: red
    texture[:, 4:, 2] = 255  # u > 0.5: blue
    mesh["materials"] = [{"base_color_factor": [1.0, 1.0, 1.0, 1.0], "base_color_texture": texture,
                          "metallic_factor": 0.0, "roughness_factor": 1.0, "alpha_mode": "OPAQUE"}]
    verts, faces, textured = _textured_mesh(mesh, torch.device("cpu"))
    assert textured is not None and textured.uvs is not None
    # the same triangles, corner by corner (corners welded only where position and UV agree)
    assert faces.shape == (n_faces, 3)
    assert torch.equal(verts[faces], torch.as_tensor(mesh["vertices"]).float()[torch.as_tensor(mesh["faces"]).long()])
    cam = sample_training_cameras(1, torch.Generator().manual_seed(0), resolution=32, r_min=2.0, r_max=2.5)
    x = batch["material"]
    pred = VoxelAttributes(x.coords[:, 1:], x.feats * 0.5 + 0.5, RES)
    maps = _render_material(verts, faces, cam, 32, {"pred": pred}, textured, "torch")
    gt = maps["gt"][0]
    covered = gt[5] > 0
    red, blue = gt[0][covered], gt[2][covered]
    assert covered.sum() > 20
    # every covered pixel is one of the two texels' colours, and both halves of the texture show up
    assert torch.all(torch.minimum((red - 1).abs() + blue.abs(), red.abs() + (blue - 1).abs()) < 1e-4)
    assert bool((red > 0.5).any()) and bool((blue > 0.5).any())
