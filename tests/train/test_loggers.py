"""Loggers: csv by default, tensorboard as an option, wandb offline (no network) writing a run dir."""

from __future__ import annotations

import csv

import pytest

from trellis2.train.config import compose_config
from trellis2.train.run import train


def test_csv_is_the_default_logger(tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=fast"], output_dir=tmp_path)
    assert list(cfg.logger) == ["csv"]
    train(cfg)
    rows = list(csv.DictReader(open(tmp_path / "csv" / "version_0" / "metrics.csv")))
    losses = [r["train/loss"] for r in rows if r.get("train/loss")]
    assert len(losses) == 2
    assert any(r.get("perf/samples_per_s") for r in rows)  # throughput callback: samples per second
    assert any(r.get("train/grad_norm") for r in rows)


def test_no_logger_still_trains(tmp_path):
    cfg = compose_config(["+experiment=toy", "debug=fast", "~logger"], output_dir=tmp_path)
    assert train(cfg)["global_step"] == 2  # the learning-rate monitor is dropped, not an error
    assert not (tmp_path / "csv").exists()


@pytest.mark.slow
def test_wandb_offline_and_tensorboard_write_their_run_directories(tmp_path, monkeypatch):
    wandb = pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_DISABLE_GIT", "true")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    cfg = compose_config(["+experiment=toy", "debug=fast", "logger=[csv,tensorboard,wandb]"], output_dir=tmp_path)
    try:
        summary = train(cfg)
    finally:
        wandb.finish()
    assert summary["status"] == "finished"
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, list((tmp_path / "wandb").iterdir()) if (tmp_path / "wandb").exists() else "no wandb dir"
    assert list(runs[0].glob("run-*.wandb")), list(runs[0].iterdir())
    assert runs[0].name.endswith(cfg.logger.wandb.id)  # the id derived from the output dir: resumable
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert (tmp_path / "csv" / "version_0" / "metrics.csv").is_file()
