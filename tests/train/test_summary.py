"""What a run tells the person who started it: one summary line, the bf16 warning on a CPU without
fast bf16, a step progress bar for step-based runs."""

from __future__ import annotations

import json

import pytest
import torch

import trellis2.train.run as train_run
from trellis2.callbacks.progress import StepProgressBar
from trellis2.train.config import compose_config
from trellis2.train.run import run, summary_line


def test_a_run_ends_with_one_summary_line(tmp_path, capsys):
    assert run(compose_config(["+experiment=toy", "debug=fast", "trainer.max_steps=3"], output_dir=tmp_path)) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("trellis2.train: finished")]
    assert len(lines) == 1, lines
    line = lines[0]
    assert "step 3/3" in line and str(tmp_path) in line and "train/loss" in line
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert f"train/loss={summary['metrics']['train/loss']:.4g}" in line


def test_summary_line_of_a_preempted_run():
    line = summary_line({"status": "preempted", "global_step": 12, "max_steps": 40, "output_dir": "/x",
                         "metrics": {"train/loss": 0.5, "val/loss": 0.25, "perf/samples_per_s": 3.0}})
    assert line == "preempted at step 12/40 | train/loss=0.5 val/loss=0.25 | /x"


def test_bf16_on_a_cpu_without_fast_bf16_warns_with_the_measured_figures(tmp_path, monkeypatch, capsys):
    speeds = {torch.float32: 20.0, torch.bfloat16: 1.5}
    monkeypatch.setattr(train_run, "matmul_gflops", lambda dtype: speeds[dtype])
    monkeypatch.setattr(train_run, "cpu_model", lambda: "Some CPU 9000")
    cfg = compose_config(["+experiment=toy", "debug=fast", "trainer/precision=bf16_mixed"], output_dir=tmp_path)
    with pytest.warns(RuntimeWarning, match="bf16"):
        assert run(cfg) == 0
    err = capsys.readouterr().err
    assert "Some CPU 9000" in err and "1.50 GFLOP/s" in err and "20.00 GFLOP/s" in err and "13.3×" in err
    assert json.loads((tmp_path / "summary.json").read_text())["warnings"]
    speeds[torch.bfloat16] = 18.0  # fast bf16: no warning
    assert train_run._warn_slow_bf16(cfg) is None
    fp32 = compose_config(["+experiment=toy", "debug=fast"], output_dir=tmp_path)
    speeds[torch.bfloat16] = 1.0
    assert train_run._warn_slow_bf16(fp32) is None  # fp32 runs are not measured


class _Trainer:
    def __init__(self, max_steps, global_step, epoch=0):
        self.max_steps, self.global_step, self.current_epoch = max_steps, global_step, epoch


def test_step_progress_bar_counts_steps_out_of_max_steps(monkeypatch):
    bar = StepProgressBar()
    monkeypatch.setattr(bar, "get_metrics", lambda trainer, module: {"loss": 1.0})

    class Tqdm:
        total = n = None

        def set_description(self, text, refresh=True):
            self.desc = text

        def set_postfix(self, *a, **k):
            pass

        def refresh(self):
            pass

    bar._train_progress_bar = Tqdm()
    trainer = _Trainer(max_steps=40, global_step=13, epoch=14)
    bar._show(trainer, None)
    assert (bar.train_progress_bar.n, bar.train_progress_bar.total) == (13, 40)
    assert bar.train_progress_bar.desc == "step (epoch 14)"
    assert "-" not in bar.train_progress_bar.desc


def test_summary_line_shows_the_chosen_metrics_before_and_after_and_names_the_picture():
    summary = {"status": "finished", "global_step": 100, "max_steps": 100, "output_dir": "/runs/a",
               "metrics": {"train/loss": 0.5, "eval/normal_psnr": 21.25, "val/structure_iou": 0.93},
               "eval_at_start": {"eval/normal_psnr": 17.5}, "reconstruction_image": "/runs/a/overview.png"}
    line = summary_line(summary, keys=["eval/normal_psnr", "val/structure_iou", "val/missing"])
    assert line == ("finished at step 100/100 | eval/normal_psnr=17.5→21.25 val/structure_iou=0.93"
                    " | picture /runs/a/overview.png | /runs/a")
