"""init_from: weights only, shape-tolerant, with a report of skipped keys; training then proceeds."""

from __future__ import annotations

import json

import pytest
import torch

from trellis2.models.weights import read_checkpoint
from trellis2.train.config import compose_config
from trellis2.train.run import train


@pytest.fixture(scope="module")
def deeper_checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("source")
    cfg = compose_config(["+experiment=toy", "debug=fast", "model.depth=3", "callbacks.ema.decay=0.5"], output_dir=out)
    train(cfg)
    return out / "checkpoints" / "last.ckpt"


def test_mismatched_checkpoint_reports_skipped_keys_and_trains(deeper_checkpoint, tmp_path):
    # target: one block fewer (unexpected keys) and 3 outputs instead of 4 (head shape mismatch)
    cfg = compose_config(
        ["+experiment=toy", "debug=fast", "data.out_dim=3", f"init_from={deeper_checkpoint}"], output_dir=tmp_path
    )
    summary = train(cfg)
    assert summary["status"] == "finished" and summary["global_step"] == 2
    report = json.loads((tmp_path / "init_report.json").read_text())
    assert report["source"] == str(deeper_checkpoint)
    assert sorted(report["unexpected"]) == sorted(k for k in read_checkpoint(deeper_checkpoint)["state_dict"] if ".blocks.2." in k)
    mismatched = {row["key"]: (row["source_shape"], row["target_shape"]) for row in report["mismatched"]}
    assert mismatched == {"model.head.weight": ([4, 64], [3, 64]), "model.head.bias": ([4], [3])}
    assert report["missing"] == []  # the head is in the source, with another shape: "mismatched"
    assert report["loaded"] == 2 + 2 * 6  # stem (weight, bias) + blocks 0 and 1 (6 tensors each)


def test_loaded_tensors_are_the_source_ema_and_the_rest_keeps_its_init(deeper_checkpoint):
    from trellis2.registry import SYSTEMS

    source = read_checkpoint(deeper_checkpoint)
    model_cfg = {"name": "toy_mlp", "in_dim": 8, "out_dim": 3, "width": 64, "depth": 2}
    torch.manual_seed(0)
    system = SYSTEMS.get("toy_regression")(model=model_cfg)
    before = {k: v.clone() for k, v in system.state_dict().items()}
    report = system.load_initial_weights(str(deeper_checkpoint), use_ema=True)
    after = system.state_dict()
    for key in report.loaded:
        assert torch.equal(after[key], source["ema_state_dict"][key]), key
    assert torch.equal(after["model.head.weight"], before["model.head.weight"])
    raw = SYSTEMS.get("toy_regression")(model=model_cfg)
    raw.load_initial_weights(str(deeper_checkpoint), use_ema=False)
    assert torch.equal(raw.state_dict()["model.stem.weight"], source["state_dict"]["model.stem.weight"])
    assert not torch.equal(source["state_dict"]["model.stem.weight"], source["ema_state_dict"]["model.stem.weight"])


def test_per_module_sources_and_key_conversion_hook(deeper_checkpoint, tmp_path):
    from trellis2.recipes.toy_regression import ToyRegressionSystem

    source = read_checkpoint(deeper_checkpoint)
    official_style = {"net." + k.removeprefix("model."): v for k, v in source["state_dict"].items()}
    path = tmp_path / "official.pt"
    torch.save(official_style, path)

    class Converting(ToyRegressionSystem):
        def convert_init_state_dict(self, module_name, state):
            assert module_name == "model"
            return {k.removeprefix("net."): v for k, v in state.items()}

    system = Converting(model={"name": "toy_mlp", "in_dim": 8, "out_dim": 4, "depth": 3})
    report = system.load_initial_weights({"model": str(path)})
    assert report.missing == report.unexpected == [] and not report.mismatched
    assert torch.equal(system.model.head.weight, source["state_dict"]["model.head.weight"])
    with pytest.raises(KeyError, match="exports \\['model'\\]"):
        system.load_initial_weights({"decoder": str(path)})
    with pytest.raises(FileNotFoundError):
        system.load_initial_weights(str(tmp_path / "missing.safetensors"))


def test_resuming_ignores_init_from(deeper_checkpoint, tmp_path):
    overrides = ["+experiment=toy", "debug=fast", "model.depth=3"]
    train(compose_config(overrides, output_dir=tmp_path))
    cfg = compose_config([*overrides, "trainer.max_steps=3", f"init_from={deeper_checkpoint}"], output_dir=tmp_path)
    summary = train(cfg)
    assert summary["resumed_from"] and summary["init_report"] is None and summary["global_step"] == 3


def test_init_report_names_the_weights_and_warns_about_a_young_ema(deeper_checkpoint, tmp_path, capsys):
    from trellis2.train.run import run

    cfg = compose_config(["+experiment=toy", "debug=fast", "model.depth=3", "callbacks.ema.decay=0.9999",
                          f"init_from={deeper_checkpoint}"], output_dir=tmp_path)
    assert run(cfg) == 0
    report = json.loads((tmp_path / "init_report.json").read_text())
    assert report["weights"] == {"system": "ema"}
    assert report["ema_updates"] == 2 and report["ema_decay"] == 0.5  # the source run: 2 steps at decay 0.5
    assert report["warnings"] == []  # 2 updates >= time constant 1 / (1 - 0.5)
    young = tmp_path / "young"
    train(compose_config(["+experiment=toy", "debug=fast", "model.depth=3", "callbacks.ema.decay=0.9999"], output_dir=young))
    cfg = compose_config(["+experiment=toy", "debug=fast", "model.depth=3", f"init_from={young}/checkpoints/last.ckpt"],
                         output_dir=tmp_path / "from_young")
    assert run(cfg) == 0
    report = json.loads((tmp_path / "from_young" / "init_report.json").read_text())
    assert report["weights"] == {"system": "ema"} and report["ema_updates"] == 2
    assert "only 2 optimizer steps" in report["warnings"][0] and "init_from_ema=false" in report["warnings"][0]
    assert "init_from: the EMA weights have averaged only 2" in capsys.readouterr().err
    raw = compose_config(["+experiment=toy", "debug=fast", "model.depth=3", "init_from_ema=false",
                          f"init_from={young}/checkpoints/last.ckpt"], output_dir=tmp_path / "raw")
    assert run(raw) == 0
    report = json.loads((tmp_path / "raw" / "init_report.json").read_text())
    assert report["weights"] == {"system": "raw"} and report["warnings"] == []
