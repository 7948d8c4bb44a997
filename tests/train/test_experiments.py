"""Every experiment in conf/experiment/ composes, instantiates and trains 2 steps on a CPU with
``debug=fast`` — experiments added later are covered automatically. How long that takes is measured by
``tools/bench_experiments.py`` (a benchmark, not a test: wall-clock time depends on the machine's load)."""

from __future__ import annotations

import json

import pytest
import torch

from trellis2.train.config import CONFIG_DIR, compose_config
from trellis2.train.build import build
from trellis2.train.run import train

EXPERIMENTS = sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))


def test_there_are_experiments():
    assert "toy" in EXPERIMENTS


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_experiment_trains_two_steps_on_cpu(experiment, tmp_path):
    torch.set_num_threads(1)
    cfg = compose_config([f"+experiment={experiment}", "debug=fast"], output_dir=tmp_path)
    assert cfg.trainer.max_steps == 2 and cfg.trainer.accelerator == "cpu"
    parts = build(cfg)  # instantiates everything once on its own: plugin names and signatures resolve
    assert parts["system"]._trainer is None and parts["trainer"].max_steps == 2
    summary = train(cfg)
    assert summary["status"] == "finished"
    assert summary["global_step"] == 2
    assert all(torch.isfinite(torch.tensor(v)) for k, v in summary["metrics"].items() if "loss" in k)
    assert (tmp_path / "checkpoints" / "last.ckpt").exists()
    assert (tmp_path / "config.yaml").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["global_step"] == 2


@pytest.mark.parametrize("precision", ["fp32", "bf16_mixed", "bf16_true", "fp16_mixed"])
def test_precision_presets_train_on_cpu(precision, tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=fast", f"trainer/precision={precision}"], output_dir=tmp_path)
    parts = build(cfg)
    plugin = parts["trainer"].precision_plugin
    summary = train(cfg)
    assert summary["global_step"] == 2
    if precision == "fp16_mixed":
        assert plugin.scaler._init_scale == 2.0**20 and plugin.scaler._growth_interval == 1000
        assert summary["metrics"]["train/loss_scale_log2"] <= 20.0
    else:
        assert "train/loss_scale_log2" not in summary["metrics"]
