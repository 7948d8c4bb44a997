"""A follow-up recipe starts from the newest finished run of another (``trellis2.latest_checkpoint``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trellis2.train.config import ConfigError, latest_checkpoint

REPO_ROOT = Path(__file__).resolve().parents[2]


def _run(runs: Path, name: str, status: str, mtime: float, checkpoint: bool = True) -> Path:
    run = runs / name
    (run / "checkpoints").mkdir(parents=True)
    if checkpoint:
        (run / "checkpoints" / "last.ckpt").write_bytes(b"x")
    (run / "summary.json").write_text(json.dumps({"status": status}))
    os.utime(run / "summary.json", (mtime, mtime))
    return run / "checkpoints" / "last.ckpt"


def test_the_newest_finished_run_with_a_checkpoint_is_chosen(tmp_path):
    now = time.time()
    older = _run(tmp_path, "a", "finished", now - 300)
    _run(tmp_path, "b", "preempted", now - 100)              # newer but not finished
    _run(tmp_path, "c", "finished", now - 50, checkpoint=False)  # finished without a checkpoint
    assert latest_checkpoint(tmp_path, "quickstart") == str(older)
    newest = _run(tmp_path, "d", "finished", now - 10)
    assert latest_checkpoint(tmp_path, "quickstart") == str(newest)


def test_no_finished_run_names_the_command_to_run_first(tmp_path):
    with pytest.raises(ConfigError, match=r"python -m trellis2.train \+experiment=quickstart` first"):
        latest_checkpoint(tmp_path / "quickstart" / "runs", "quickstart")


def test_stage2_without_a_quickstart_run_exits_2_before_torch_loads(tmp_path):
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "trellis2.train", "+experiment=quickstart_stage2",
                           f"paths.log_dir={tmp_path}"], capture_output=True, text=True, cwd=tmp_path, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("trellis2.train:")]
    assert lines == [f"trellis2.train: configuration error: init_from: no finished `quickstart` run under "
                     f"{tmp_path}/quickstart/runs; run `python -m trellis2.train +experiment=quickstart` first "
                     "(with the same paths.log_dir), or pass init_from=PATH"]
    assert "| torch" not in proc.stderr  # -X importtime: the check ran before torch was imported
