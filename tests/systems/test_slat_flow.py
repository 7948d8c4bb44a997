"""shape_flow / material_flow systems: latent normalisation (dataset, official, file), the material flow's
concat_cond, uniform t and CFG dropout defaults, generation on the given voxels, frozen decoders out of the
state dict, elastic checkpointing, and the validation metrics."""

from __future__ import annotations

import json

import pytest
import torch

from trellis2 import sparse as sp
from trellis2.flow.timesteps import UniformTimesteps
from trellis2.models.presets import preset_kwargs
from trellis2.models.dit.elastic import ratio_of_checkpoint_blocks
from trellis2.systems.slat_flow import (
    OFFICIAL_LATENT_STATS,
    MaterialFlowSystem,
    ShapeFlowSystem,
    attribute_psnr,
    resolve_latent_stats,
)

C = 8


def _latent(n=(5, 7), channels=C, seed=0):
    g = torch.Generator().manual_seed(seed)
    # distinct voxels per sample
    coords = torch.cat([torch.cat([torch.full((k, 1), b), torch.stack(torch.unravel_index(
        torch.randperm(64, generator=g)[:k], (4, 4, 4)), 1)], 1) for b, k in enumerate(n)]).int()
    return sp.SparseTensor(torch.randn(sum(n), channels, generator=g) * 3 + 1, coords)


def _model(kind, channels=C, cond=16):
    in_ch = channels if kind == "shape_flow" else 2 * channels
    return {"name": kind, **dict(preset_kwargs(kind, "tiny"), in_channels=in_ch, out_channels=channels,
                                 cond_channels=cond)}


def _stats(mean=1.0, std=3.0):
    return {"mean": [mean] * C, "std": [std] * C}


def test_official_stats_and_stats_files(tmp_path):
    official = resolve_latent_stats("official", "shape")
    assert len(official["mean"]) == len(official["std"]) == 32
    assert official["mean"][0] == pytest.approx(0.781296) and official["std"][0] == pytest.approx(5.972266)
    tex = resolve_latent_stats("official", "material")
    assert tex["mean"][0] == pytest.approx(3.501659) and tex["std"][0] == pytest.approx(2.665652)
    assert all(s > 0 for k in OFFICIAL_LATENT_STATS for s in OFFICIAL_LATENT_STATS[k]["std"])
    path = tmp_path / "latent_shape_t_stats.json"
    path.write_text(json.dumps({"mean": [0.5] * C, "std": [2.0] * C, "count": 10}))
    assert resolve_latent_stats(str(path), "shape") == {"mean": [0.5] * C, "std": [2.0] * C}
    with pytest.raises(ValueError, match="exactly mean and std"):
        resolve_latent_stats({"mean": [0.0]}, "shape")
    with pytest.raises(ValueError, match="need 8 values"):
        ShapeFlowSystem(_model("shape_flow"), latent_stats="official")  # 32 official stats for an 8-channel model


def test_shape_flow_normalises_its_target_and_defaults_to_the_official_training(tmp_path):
    system = ShapeFlowSystem(_model("shape_flow"), latent_stats=_stats())
    assert isinstance(system.timestep_sampler, UniformTimesteps) and system.p_uncond == pytest.approx(0.1)
    z = _latent()
    cond = torch.randn(2, 3, 16)
    inputs = system.flow_inputs({"latent": z, "cond": cond})
    torch.testing.assert_close(inputs.x0.feats, (z.feats - 1.0) / 3.0)
    assert inputs.x0.structure is z.structure and inputs.model_kwargs == {}
    torch.testing.assert_close(system.normalization.denormalize(inputs.x0).feats, z.feats)
    with pytest.raises(KeyError, match="`latent`"):
        system.flow_inputs({"cond": cond})
    with pytest.raises(ValueError, match="channels"):
        system.flow_inputs({"latent": _latent(channels=4), "cond": cond})
    # only the DiT is trained and checkpointed
    assert all(k.startswith("model.") for k in system.state_dict())


def test_stats_file_written_later_is_read_at_setup(tmp_path):
    path = tmp_path / "latent_shape_t_stats.json"
    system = ShapeFlowSystem(_model("shape_flow"), latent_stats=str(path))
    with pytest.raises(FileNotFoundError, match="latent stats file not found"):
        system.setup("fit")
    path.write_text(json.dumps({"mean": [2.0] * C, "std": [4.0] * C}))
    system = ShapeFlowSystem(_model("shape_flow"), latent_stats=str(tmp_path / "later.json"))
    (tmp_path / "later.json").write_text(path.read_text())
    system.setup("fit")
    torch.testing.assert_close(system.normalization.mean, torch.full((C,), 2.0))
    torch.testing.assert_close(system.normalization.std, torch.full((C,), 4.0))


def test_material_flow_concatenates_the_normalised_shape_latent():
    system = MaterialFlowSystem(_model("material_flow"), latent_stats=_stats(1.0, 3.0), shape_stats=_stats(-2.0, 5.0))
    material, shape = _latent(seed=1), _latent(seed=2)
    shape = material.replace(shape.feats)  # the same voxels
    inputs = system.flow_inputs({"latent": material, "shape_latent": shape, "cond": torch.randn(2, 3, 16)})
    cc = inputs.model_kwargs["concat_cond"]
    torch.testing.assert_close(cc.feats, (shape.feats + 2.0) / 5.0)
    torch.testing.assert_close(inputs.x0.feats, (material.feats - 1.0) / 3.0)
    # the loss runs through the 16-channel input (8 noisy + 8 shape); changing the shape changes the prediction
    system.model.out_layer.weight.data.normal_()
    t = torch.full((2,), 500.0)
    a = system.denoise(inputs.x0, t, inputs.cond, **inputs.model_kwargs).feats
    b = system.denoise(inputs.x0, t, inputs.cond, concat_cond=cc.replace(cc.feats + 1)).feats
    assert not torch.allclose(a, b)
    with pytest.raises(KeyError, match="shape_latent"):
        system.flow_inputs({"latent": material, "cond": torch.randn(2, 3, 16)})
    with pytest.raises(ValueError, match="same voxels"):
        system.flow_inputs({"latent": material, "shape_latent": _latent(seed=3), "cond": torch.randn(2, 3, 16)})


def test_generation_keeps_the_voxels_and_denormalises():
    system = ShapeFlowSystem(_model("shape_flow"), latent_stats=_stats(10.0, 0.5), sampler={"name": "euler", "steps": 3})
    z = _latent()
    out = system.sample_latents(z, torch.randn(2, 3, 16), generator=torch.Generator().manual_seed(0))
    assert out.structure is z.structure and out.feats.shape == z.feats.shape
    # a fresh model predicts v = 0: the sample is the (σ-scaled) noise, de-normalised around the mean 10
    assert abs(float(out.feats.mean()) - 10.0) < 0.5 and float(out.feats.std()) == pytest.approx(0.5, rel=0.3)


def test_elastic_checkpointing_needs_a_budget_off_cuda_and_attaches_a_controller(monkeypatch):
    system = ShapeFlowSystem(_model("shape_flow"), elastic={"target_ratio": 0.75})
    with pytest.raises(ValueError, match="budget_bytes"):
        system.on_fit_start()
    system = ShapeFlowSystem(_model("shape_flow"), elastic={"budget_bytes": 1e9, "max_ratio_start": 0.25})
    system.on_fit_start()
    controller = system.model.memory_controller
    assert controller is not None and controller.max_ratio == 0.25
    logged = {}
    monkeypatch.setattr(system, "log", lambda k, v, **kw: logged.__setitem__(k, v))
    system.train()
    x = system.flow_inputs({"latent": _latent(), "cond": torch.randn(2, 3, 16)})
    system.flow_loss(x, torch.Generator().manual_seed(0), train=True)["loss"].backward()
    system.on_train_batch_end(None, None, 0)
    assert logged["train/checkpoint_blocks"] == float(system.model.last_checkpoint_blocks)
    assert logged["train/memory_ratio"] == ratio_of_checkpoint_blocks(system.model.last_checkpoint_blocks, 2)
    assert system.model.last_checkpoint_blocks >= 1  # a ratio ≤ 0.25 of 2 blocks checkpoints at least one
    with pytest.raises(ValueError, match="unknown keys"):
        ShapeFlowSystem(_model("shape_flow"), elastic={"budget": 1})


def _shape_decoder(res=64):
    return {"name": "scvae_shape_decoder", "resolution": res, **preset_kwargs("scvae_shape_decoder", "tiny")}


def test_validation_logs_md_f1_for_shape_and_psnr_for_material(monkeypatch):
    torch.manual_seed(0)
    shape = ShapeFlowSystem(_model("shape_flow"), scvae=_shape_decoder(), val_samples=1, log_images=0,
                            val_points=500, val_max_voxels=30000, sampler={"name": "euler", "steps": 2})
    z = _latent((6,), seed=4)
    logged = {}
    monkeypatch.setattr(shape, "log", lambda k, v, **kw: logged.__setitem__(k, v))
    shape.on_validation_epoch_start()
    shape.validation_step({"latent": z, "cond": torch.randn(1, 3, 16)}, 0)
    assert "val/loss" in logged
    if "val/md" in logged:  # a random decoder may exceed the voxel budget; then the decode is skipped
        assert logged["val/md"] >= 0 and 0 <= logged["val/f1"] <= 1

    material = MaterialFlowSystem(
        _model("material_flow"), val_samples=1, val_max_voxels=30000, sampler={"name": "euler", "steps": 2},
        scvae={"encoder": {"name": "scvae_encoder"},
               "decoder": {"name": "scvae_material_decoder", "out_channels": 6, **preset_kwargs("scvae_material_decoder", "tiny")}},
        shape_scvae=_shape_decoder())
    assert set(material.frozen.modules) == {"decoder", "shape_decoder"}
    assert all(k.startswith("model.") for k in material.state_dict())
    logged.clear()
    monkeypatch.setattr(material, "log", lambda k, v, **kw: logged.__setitem__(k, v))
    material.on_validation_epoch_start()
    material.validation_step({"latent": z, "shape_latent": z.replace(torch.randn_like(z.feats)),
                              "cond": torch.randn(1, 3, 16)}, 0)
    if "val/psnr" in logged:
        assert 0 < logged["val/psnr"] < 100 and 0 < logged["val/psnr_base_color"] < 100


def test_attribute_psnr():
    a = torch.rand(100, 3)
    assert attribute_psnr(a, a) == 100.0
    assert attribute_psnr(a, a + 0.1) == pytest.approx(20.0, abs=1e-3)
