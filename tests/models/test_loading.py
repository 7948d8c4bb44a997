"""``load_model``: every kind of source (config mapping, preset, trellis2 export, official checkpoint, training
checkpoint file or sharded directory) on tiny models the tests build and save, and the errors that name the
file and what to do."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

import trellis2.models
from trellis2.models import build, load_model
from trellis2.models.loading import WeightsMismatchError
from trellis2.models.presets import UnknownPresetError
from trellis2.models.ss_vae import SSVAEDecoder, SSVAEEncoder
from trellis2.recipes.toy_mlp import ToyMLP
from trellis2.models.weights import (CHECKPOINT_META_KEY, EMA_STATE_KEY, EXPORT_FORMAT, SHARDED_META_FILE,
                                     export_checkpoint)
from trellis2.registry import UnknownPluginError

TOY = {"name": "toy_mlp", "in_dim": 4, "out_dim": 2, "width": 8, "depth": 2}
TOY_SMALL = {**TOY, "width": 6, "depth": 1}
SS_ENCODER_ARGS = {"in_channels": 1, "latent_channels": 8, "num_res_blocks": 1, "num_res_blocks_middle": 1,
                   "channels": [8, 16, 32], "use_fp16": False}


def _toy(seed: int, config=TOY) -> ToyMLP:
    torch.manual_seed(seed)
    return load_model(config)


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return set(sa) == set(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)


def _checkpoint_dict(seed: int = 0, ema: bool = True) -> tuple[dict, dict[str, torch.nn.Module]]:
    """A Lightning checkpoint as a trellis2 system writes it: two exported modules, raw weights and an EMA."""
    raw = {"encoder": _toy(seed), "decoder": _toy(seed + 1, TOY_SMALL)}
    averaged = {"encoder": _toy(seed + 2), "decoder": _toy(seed + 3, TOY_SMALL)}
    state = {f"{part}.{k}": v for part, m in raw.items() for k, v in m.state_dict().items()}
    checkpoint = {
        "state_dict": state, "pytorch-lightning_version": "2.5.0", "global_step": 7,
        CHECKPOINT_META_KEY: {"exports": {"encoder": {"prefix": "encoder.", "model": dict(TOY)},
                                          "decoder": {"prefix": "decoder.", "model": dict(TOY_SMALL)}}},
    }
    if ema:
        checkpoint[EMA_STATE_KEY] = {f"{part}.{k}": v for part, m in averaged.items() for k, v in m.state_dict().items()}
    return checkpoint, {**{f"raw_{k}": m for k, m in raw.items()}, **{f"ema_{k}": m for k, m in averaged.items()}}


@pytest.fixture
def checkpoint(tmp_path):
    ckpt, modules = _checkpoint_dict()
    path = tmp_path / "last.ckpt"
    torch.save(ckpt, path)
    return path, modules


def _official_ss_encoder(folder: Path) -> tuple[Path, SSVAEEncoder]:
    """``ss_enc_tiny.json`` (``{name, args}``) + fp16 ``ss_enc_tiny.safetensors``, as the release ships them."""
    torch.manual_seed(0)
    enc = load_model({"name": "SparseStructureEncoder", "args": SS_ENCODER_ARGS})
    for p in enc.parameters():
        torch.nn.init.normal_(p, std=0.2)
    (folder / "ss_enc_tiny.json").write_text(json.dumps({"name": "SparseStructureEncoder", "args": SS_ENCODER_ARGS}))
    save_file({k: v.half().contiguous() for k, v in enc.state_dict().items()}, str(folder / "ss_enc_tiny.safetensors"))
    return folder / "ss_enc_tiny.safetensors", enc


# --- the sources ---------------------------------------------------------------------------------
def test_a_config_mapping_builds_through_the_registry_and_takes_weights(tmp_path, checkpoint):
    model = load_model(TOY)
    assert isinstance(model, ToyMLP) and model.stem.in_features == 4
    reference = _toy(5)
    save_file(reference.state_dict(), str(tmp_path / "w.safetensors"))
    torch.save(reference.state_dict(), tmp_path / "w.pt")
    for weights in (tmp_path / "w.safetensors", tmp_path / "w.pt", reference.state_dict()):
        assert _same_weights(load_model(TOY, weights=weights), reference)
    # a training checkpoint as weights: the module exported under `export`, EMA unless use_ema=False
    path, modules = checkpoint
    assert _same_weights(load_model(TOY_SMALL, weights=path, export="decoder"), modules["ema_decoder"])
    assert _same_weights(load_model(TOY_SMALL, weights=path, export="decoder", use_ema=False), modules["raw_decoder"])


def test_a_preset_config_is_the_preset_updated_by_the_given_arguments(tmp_path):
    torch.manual_seed(0)
    a = load_model({"name": "ss_vae_decoder", "preset": "tiny"})
    torch.manual_seed(0)
    assert _same_weights(a, build("ss_vae_decoder", "tiny")) and isinstance(a, SSVAEDecoder)
    wider = load_model({"name": "ss_vae_decoder", "preset": "tiny", "latent_channels": 4})
    assert wider.input_layer.in_channels == 4
    # official per-network weights (no config beside them, fp16) into a preset's module, cast to fp32
    ref = build("scvae_shape_decoder", "tiny")
    half = {k: (v.normal_() if v.is_floating_point() else v).half() for k, v in ref.state_dict().items()}
    path = tmp_path / "shape_dec.safetensors"
    save_file(half, str(path))
    dec = load_model({"name": "scvae_shape_decoder", "preset": "tiny"}, weights=path)
    for k, v in dec.state_dict().items():
        assert v.dtype == torch.float32
        torch.testing.assert_close(v, half[k].float())
    bad = dict(half)
    bad["from_latent.weight"] = torch.zeros(3, 3, dtype=torch.half)
    with pytest.raises(ValueError, match="other shapes"):
        load_model({"name": "scvae_shape_decoder", "preset": "tiny"}, weights=bad)


def test_an_export_round_trips_from_the_checkpoint(checkpoint, tmp_path):
    path, modules = checkpoint
    written = export_checkpoint(path, tmp_path / "exported")
    assert sorted(p.name for p in written) == ["decoder.json", "decoder.safetensors", "encoder.json", "encoder.safetensors"]
    for name in ("encoder", "decoder"):
        for source in (tmp_path / "exported" / f"{name}.safetensors", tmp_path / "exported" / f"{name}.json"):
            model = load_model(source, expect=ToyMLP)
            assert _same_weights(model, modules[f"ema_{name}"]), source
    # weights= replaces the file beside the config
    other = _toy(9)
    save_file(other.state_dict(), str(tmp_path / "other.safetensors"))
    assert _same_weights(load_model(tmp_path / "exported" / "encoder.json", weights=tmp_path / "other.safetensors"), other)


def test_a_training_checkpoint_gives_the_exported_module_with_its_ema(checkpoint, tmp_path):
    path, modules = checkpoint
    assert _same_weights(load_model(path, export="encoder"), modules["ema_encoder"])
    assert _same_weights(load_model(path, export="encoder", use_ema=False), modules["raw_encoder"])
    with pytest.raises(ValueError, match=r"exports \['decoder', 'encoder'\]; choose one with export="):
        load_model(path)
    with pytest.raises(KeyError, match="exports no 'model'"):
        load_model(path, export="model")
    # without an EMA the raw weights; one export needs no export=
    ckpt, mods = _checkpoint_dict(seed=3, ema=False)
    del ckpt[CHECKPOINT_META_KEY]["exports"]["decoder"]
    torch.save(ckpt, tmp_path / "one.ckpt")
    assert _same_weights(load_model(tmp_path / "one.ckpt"), mods["raw_encoder"])


def test_a_sharded_checkpoint_directory_is_consolidated(tmp_path):
    import torch.distributed.checkpoint as dcp

    ckpt, modules = _checkpoint_dict(seed=1)
    folder = tmp_path / "last.ckpt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "assuming the intent is to save in a single process"
        dcp.save({"model": ckpt.pop("state_dict")}, checkpoint_id=str(folder))
    torch.save(ckpt, folder / SHARDED_META_FILE)
    assert _same_weights(load_model(folder, export="decoder"), modules["ema_decoder"])


def test_an_official_checkpoint_json_and_safetensors(tmp_path):
    weights, reference = _official_ss_encoder(tmp_path)
    for source in (weights, weights.with_suffix(".json")):
        enc = load_model(source, expect=SSVAEEncoder)
        assert all(v.dtype == torch.float32 for v in enc.state_dict().values())
        for k, v in enc.state_dict().items():
            torch.testing.assert_close(v, reference.state_dict()[k].half().float())
    # the bare class mapping builds the module without weights; a device moves it
    bare = load_model({"name": "SparseStructureEncoder", "args": SS_ENCODER_ARGS}, device="meta")
    assert isinstance(bare, SSVAEEncoder) and next(bare.parameters()).device.type == "meta"


def test_non_strict_loading_lets_derived_buffers_be_absent_but_not_parameters(tmp_path):
    flow = build("ss_flow", preset="tiny", cond_channels=16, resolution=4)
    state = {k: v for k, v in flow.state_dict().items() if not v.is_complex()}  # without the RoPE phases
    config = {"name": "ss_flow", "preset": "tiny", "cond_channels": 16, "resolution": 4}
    with pytest.raises(WeightsMismatchError, match=r"1 missing \(e.g. \['rope_phases'\]\)"):
        load_model(config, weights=state)
    loaded = load_model(config, weights={**state, "extra.weight": torch.zeros(1)}, strict=False)
    assert torch.equal(loaded.out_layer.weight, flow.out_layer.weight)
    del state["out_layer.weight"]
    with pytest.raises(WeightsMismatchError, match="out_layer.weight") as err:
        load_model(config, weights=state, strict=False, what="SS flow")
    assert err.value.missing == ["out_layer.weight"] and str(err.value).startswith("SS flow: ")


def test_the_package_exports_load_model_without_importing_torch():
    assert trellis2.models.load_model is load_model and trellis2.models.build is build
    code = ("import sys, trellis2.models, trellis2.models.presets; assert 'torch' not in sys.modules, 'torch'; "
            "from trellis2.models import load_model; assert 'torch' in sys.modules")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        trellis2.models.nope


# --- the errors ----------------------------------------------------------------------------------
def test_missing_files_are_named(tmp_path, checkpoint):
    with pytest.raises(FileNotFoundError, match="SS VAE decoder weights not found: .*no.safetensors"):
        load_model(TOY, weights=tmp_path / "no.safetensors", what="SS VAE decoder")
    with pytest.raises(FileNotFoundError, match="model config not found: .*no.json"):
        load_model(tmp_path / "no.json")
    with pytest.raises(FileNotFoundError, match="model checkpoint not found: .*no.ckpt"):
        load_model(tmp_path / "no.ckpt")
    weights, _ = _official_ss_encoder(tmp_path)
    (tmp_path / "lone.safetensors").write_bytes(weights.read_bytes())
    with pytest.raises(FileNotFoundError, match="has no lone.json next to it.*model config or preset"):
        load_model(tmp_path / "lone.safetensors")
    weights.unlink()
    with pytest.raises(FileNotFoundError, match=r"weights not found: .*ss_enc_tiny.safetensors \(expected beside ss_enc_tiny.json\)"):
        load_model(weights.with_suffix(".json"))


def test_wrong_formats_are_refused(tmp_path, checkpoint):
    save_file(_toy(0).state_dict(), str(tmp_path / "m.safetensors"))
    (tmp_path / "m.json").write_text(json.dumps({"format": "other/2", "model": TOY}))
    with pytest.raises(ValueError, match="unknown format 'other/2', expected 'trellis2.weights/1'"):
        load_model(tmp_path / "m.safetensors")
    (tmp_path / "m.json").write_text(json.dumps({"model": TOY}))
    with pytest.raises(ValueError, match="neither a trellis2 export"):
        load_model(tmp_path / "m.json")
    (tmp_path / "m.json").write_text(json.dumps({"format": EXPORT_FORMAT, "model": TOY_SMALL}))
    with pytest.raises(WeightsMismatchError, match="is it the checkpoint of m.json"):
        load_model(tmp_path / "m.json")
    with pytest.raises(ValueError, match="cannot load .*m.onnx"):
        load_model(tmp_path / "m.onnx")
    torch.save(_toy(0).state_dict(), tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="bare state dict, not a training checkpoint"):
        load_model(tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="brings its own weights"):
        load_model(checkpoint[0], weights=tmp_path / "m.safetensors", export="encoder")
    torch.save({"state_dict": {}, "pytorch-lightning_version": "2.5.0"}, tmp_path / "foreign.ckpt")
    with pytest.raises(ValueError, match="lists no exported modules"):
        load_model(tmp_path / "foreign.ckpt")


def test_wrong_types_and_names_are_refused(tmp_path, checkpoint):
    with pytest.raises(TypeError, match="holds a ToyMLP, not a SSVAEEncoder"):
        load_model(checkpoint[0], export="encoder", expect=SSVAEEncoder)
    with pytest.raises(TypeError, match="not a SSVAEEncoder or SSVAEDecoder"):
        load_model(TOY, expect=(SSVAEEncoder, SSVAEDecoder))
    with pytest.raises(ValueError, match="'name' key"):
        load_model({"width": 3})
    with pytest.raises(TypeError, match="toy_mlp.*accepted"):
        load_model({**TOY, "colour": "red"})
    with pytest.raises(UnknownPluginError, match="unknown model 'nope'; known model names: .*toy_mlp"):
        load_model({"name": "nope"})
    with pytest.raises(UnknownPluginError, match="unknown official_model 'Nope'"):
        load_model({"name": "Nope", "args": {}})
    with pytest.raises(UnknownPresetError, match="no preset 'huge'; known presets: paper, small, tiny"):
        load_model({"name": "ss_vae_decoder", "preset": "huge"})
