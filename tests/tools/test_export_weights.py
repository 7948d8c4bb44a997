"""tools/export_weights.py: checkpoint -> NAME.safetensors (EMA by default) + NAME.json, rebuildable."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from trellis2.models import load_model
from trellis2.models.weights import read_checkpoint
from trellis2.train.config import compose_config
from trellis2.train.run import train

TOOL = Path(__file__).resolve().parents[2] / "tools" / "export_weights.py"


def _tool():
    spec = importlib.util.spec_from_file_location("export_weights", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def toy_checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("toy")
    cfg = compose_config(["+experiment=toy", "debug=fast", "trainer.max_steps=4", "callbacks.ema.decay=0.5"], output_dir=out)
    train(cfg)
    return out / "checkpoints" / "last.ckpt"


def test_export_writes_ema_weights_and_a_rebuildable_config(toy_checkpoint, tmp_path, capsys):
    assert _tool().main([str(toy_checkpoint), str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.json", "model.safetensors"]
    json_mode = (tmp_path / "model.json").stat().st_mode & 0o777
    assert (tmp_path / "model.safetensors").stat().st_mode & 0o777 == json_mode  # not owner-only 0600
    config = json.loads((tmp_path / "model.json").read_text())
    assert config["model"]["name"] == "toy_mlp" and config["weights"] == "ema" and config["global_step"] == 4
    weights = load_file(str(tmp_path / "model.safetensors"))
    ckpt = read_checkpoint(toy_checkpoint)
    ema = ckpt["ema_state_dict"]
    assert set(weights) == {k.removeprefix("model.") for k in ckpt["state_dict"]}
    for key, value in weights.items():
        assert torch.equal(value, ema[f"model.{key}"]), key
    assert any(not torch.equal(ema[k], ckpt["state_dict"][k]) for k in ema)  # EMA really differs from raw

    model = load_model(tmp_path / "model.safetensors").eval()
    x = torch.randn(5, config["model"]["in_dim"])
    reference = type(model)(**{k: v for k, v in config["model"].items() if k != "name"})
    reference.load_state_dict({k.removeprefix("model."): v for k, v in ema.items()})
    assert torch.equal(model(x), reference.eval()(x))


def test_export_raw_and_cast(toy_checkpoint, tmp_path):
    assert _tool().main([str(toy_checkpoint), str(tmp_path), "--raw", "--dtype", "bf16"]) == 0
    weights = load_file(str(tmp_path / "model.safetensors"))
    raw = read_checkpoint(toy_checkpoint)["state_dict"]
    assert json.loads((tmp_path / "model.json").read_text())["weights"] == "raw"
    for key, value in weights.items():
        assert value.dtype == torch.bfloat16
        assert torch.equal(value, raw[f"model.{key}"].to(torch.bfloat16)), key


def test_export_errors_are_reported(toy_checkpoint, tmp_path, capsys):
    assert _tool().main([str(toy_checkpoint), str(tmp_path), "--module", "decoder"]) == 2
    assert "exports ['model']" in capsys.readouterr().err
    assert _tool().main([str(tmp_path / "missing.ckpt"), str(tmp_path)]) == 2


def test_exported_weights_fine_tune_through_init_from(toy_checkpoint, tmp_path):
    assert _tool().main([str(toy_checkpoint), str(tmp_path / "export")]) == 0
    path = tmp_path / "export" / "model.safetensors"
    cfg = compose_config(["+experiment=toy", "debug=fast", f"+init_from.model={path}"], output_dir=tmp_path / "ft")
    summary = train(cfg)
    report = summary["init_report"]
    assert report["loaded"] == len(load_file(str(path)))
    assert report["missing"] == report["unexpected"] == report["mismatched"] == []
