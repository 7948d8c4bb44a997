"""Preemption and resume: SIGTERM mid-run writes last.ckpt and exits 143; rerunning the same command
resumes and reaches the same state as an uninterrupted run — bit for bit on a CPU (weights, EMA,
optimizer moments, clipper buffer, per-step losses, hence the data order too)."""

from __future__ import annotations

import csv
import json
import signal
import time
from pathlib import Path

import pytest
import torch

from spine_helpers import sigterm_at, start_with_hooks
from trellis2.train.build import build
from trellis2.train.config import compose_config
from trellis2.train.run import run

N = 20
COMMON = [
    "+experiment=toy",
    f"trainer.max_steps={2 * N}",  # 40 steps of 32 batches per epoch: the resumed run crosses an epoch
    "trainer.val_check_interval=15",
    "trainer.log_every_n_steps=1",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
    "callbacks.model_checkpoint.every_n_train_steps=10",
    "callbacks.ema.decay=0.9",
    "callbacks.grad_clip.buffer_size=5",  # the percentile threshold is active from step 5 on
    "callbacks.grad_clip.percentile=50",
    "callbacks.throughput.log_every_n_steps=5",
]


def _losses(run_dir: Path) -> dict[int, float]:
    """Per-step training loss over all launches of a run (csv/version_<k>/metrics.csv, in order)."""
    losses: dict[int, float] = {}
    files = sorted((run_dir / "csv").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1]))
    for path in files:
        with open(path) as f:
            for row in csv.DictReader(f):
                if row.get("train/loss"):
                    step = int(row["step"])
                    assert step not in losses, f"step {step} logged twice"
                    losses[step] = float(row["train/loss"])
    return losses


def _clipper_state(ckpt: dict) -> dict:
    (key,) = [k for k in ckpt["callbacks"] if k.startswith("AdaptiveGradClip")]
    return ckpt["callbacks"][key]


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_sigterm_then_resume_matches_an_uninterrupted_run(tmp_path):
    interrupted, reference = tmp_path / "interrupted", tmp_path / "reference"
    marker = tmp_path / "reached"
    wait = f"+callbacks.wait={{name:test_wait_for_signal,step:{N},marker:{marker}}}"
    proc = start_with_hooks([*COMMON, wait, f"hydra.run.dir={interrupted}"], cwd=tmp_path)
    ref_proc = start_with_hooks([*COMMON, f"hydra.run.dir={reference}"], cwd=tmp_path)  # runs alongside
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert time.monotonic() < deadline, "the run never reached the pause step"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=120)[0]
    assert proc.returncode == 143, out[-3000:]
    assert "preempted at step" in out
    first = json.loads((interrupted / "summary.json").read_text())
    assert first["status"] == "preempted" and first["preempted_by_signal"] == signal.SIGTERM
    stopped_at = first["global_step"]
    assert N <= stopped_at < 2 * N
    last = interrupted / "checkpoints" / "last.ckpt"
    assert not last.is_symlink()  # the preemption checkpoint replaced the periodic link
    assert torch.load(last, weights_only=True)["global_step"] == stopped_at

    # the same command again (in this process, with the subprocesses' thread count)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert run(compose_config(COMMON, output_dir=interrupted)) == 0
    finally:
        torch.set_num_threads(threads)
    assert ref_proc.wait(timeout=120) == 0, ref_proc.communicate()[0][-3000:]
    second = json.loads((interrupted / "summary.json").read_text())
    assert second["status"] == "finished" and second["global_step"] == 2 * N
    assert second["resumed_from"] == str(last)

    got = torch.load(interrupted / "checkpoints" / "last.ckpt", weights_only=True)
    want = torch.load(reference / "checkpoints" / "last.ckpt", weights_only=True)
    assert got["global_step"] == want["global_step"] == 2 * N
    for key in want["state_dict"]:
        assert torch.equal(got["state_dict"][key], want["state_dict"][key]), key
    for key in want["ema_state_dict"]:
        assert torch.equal(got["ema_state_dict"][key], want["ema_state_dict"][key]), key
    assert not all(torch.equal(want["ema_state_dict"][k], want["state_dict"][k]) for k in want["ema_state_dict"])
    got_opt, want_opt = got["optimizer_states"][0]["state"], want["optimizer_states"][0]["state"]
    for index, state in want_opt.items():
        for name, value in state.items():
            assert torch.equal(got_opt[index][name], value), (index, name)
    got_clip, want_clip = _clipper_state(got), _clipper_state(want)
    assert torch.equal(got_clip["norms"], want_clip["norms"]) and got_clip["threshold"] == want_clip["threshold"]
    assert want_clip["threshold"] < 1.0  # the adaptive threshold was in play
    assert [p.name for p in (interrupted / "csv").glob("version_*")] == ["version_0"]  # one log, continued
    got_losses, want_losses = _losses(interrupted), _losses(reference)
    assert sorted(got_losses) == sorted(want_losses) and len(want_losses) == 2 * N
    assert got_losses == want_losses


def _assert_same_final_state(got_dir: Path, want_dir: Path) -> None:
    got = torch.load(got_dir / "checkpoints" / "last.ckpt", weights_only=True)
    want = torch.load(want_dir / "checkpoints" / "last.ckpt", weights_only=True)
    assert got["global_step"] == want["global_step"]
    diffs = {k: (got["state_dict"][k].float() - v.float()).abs().max().item() for k, v in want["state_dict"].items()}
    assert max(diffs.values()) == 0.0, sorted(diffs.items(), key=lambda kv: -kv[1])[:5]
    for key, value in want["ema_state_dict"].items():
        assert torch.equal(got["ema_state_dict"][key], value), key
    got_opt, want_opt = got["optimizer_states"][0]["state"], want["optimizer_states"][0]["state"]
    for index, state in want_opt.items():
        for name, value in state.items():
            assert torch.equal(got_opt[index][name], value), (index, name)


# Experiments with a shard data loader: several batches per epoch (one asset per batch), so the SIGTERM
# lands mid-epoch and the resumed run must continue the epoch where it stopped, not restart it.
SHARD_RUNS = {
    "quickstart": ["+experiment=quickstart", "debug=fast", "data.max_batch_size=1"],
    "scvae_stage1": ["+experiment=scvae_stage1", "debug=fast", "data.max_batch_size=1", "trainer/precision=fp32"],
}


@pytest.mark.slow
@pytest.mark.timeout(1800)  # three runs, one after the other
@pytest.mark.parametrize("experiment", sorted(SHARD_RUNS))
def test_resume_is_exact_for_shard_experiments(experiment, tmp_path):
    args = [*SHARD_RUNS[experiment], "trainer.max_steps=5", "callbacks.ema.decay=0.9"]
    # the first run makes the synthetic data in its own process (as quickstart's first run does); the
    # interrupted run and its rerun find it made: all three must end in the same state
    args.append(f"data.path={tmp_path / 'data'}")
    interrupted, reference = tmp_path / "interrupted", tmp_path / "reference"
    ref_proc = start_with_hooks([*args, f"hydra.run.dir={reference}"], cwd=tmp_path)
    assert ref_proc.wait(timeout=600) == 0, ref_proc.communicate()[0][-3000:]
    sigterm_at(args, interrupted, 2, tmp_path)  # stops at step 3 of 2-batch epochs: the middle of epoch 1
    assert json.loads((interrupted / "summary.json").read_text())["global_step"] == 3
    rerun = start_with_hooks([*args, f"hydra.run.dir={interrupted}"], cwd=tmp_path)
    out = rerun.communicate(timeout=600)[0]
    assert rerun.returncode == 0, out[-3000:]
    summary = json.loads((interrupted / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["resumed_from"]
    _assert_same_final_state(interrupted, reference)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_the_same_command_resumes_a_preempted_run_but_never_a_finished_one(tmp_path):
    """Default (timestamped) run directories: the rerun finds the preempted run by task name and config
    hash and continues it; once it finished, the same command starts a new run."""
    marker = tmp_path / "reached"
    # the pause is part of the command (so of the config hash): the fresh third run sits in it until timeout
    wait = f"+callbacks.wait={{name:test_wait_for_signal,step:4,marker:{marker},timeout:15}}"
    args = ["+experiment=toy", "debug=fast", "trainer.max_steps=12", "task_name=rerun", wait]
    proc = start_with_hooks(args, cwd=tmp_path)
    deadline = time.monotonic() + 300
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=300)[0]
    assert proc.returncode == 143, out[-3000:]
    (run_dir,) = (tmp_path / "outputs" / "rerun" / "runs").iterdir()
    first = json.loads((run_dir / "summary.json").read_text())
    assert "to resume run: cd " in out and "python -m trellis2.train" in out
    command = out.split("to resume run: ")[1].splitlines()[0]
    assert "trainer.max_steps=12" in command and "hydra.run.dir" not in command  # the same command

    time.sleep(1.1)  # the next launch gets another timestamped directory
    again = start_with_hooks(args, cwd=tmp_path)
    out = again.communicate(timeout=300)[0]
    assert again.returncode == 0, out[-3000:]
    assert f"resuming the preempted run {run_dir}" in out
    second = json.loads((run_dir / "summary.json").read_text())
    assert second["status"] == "finished" and second["global_step"] == 12
    assert second["resumed_from"] == str(run_dir / "checkpoints" / "last.ckpt")
    assert second["config_hash"] == first["config_hash"]

    time.sleep(1.1)
    third = start_with_hooks(args, cwd=tmp_path)
    out = third.communicate(timeout=300)[0]
    assert third.returncode == 0, out[-3000:]
    assert "resuming the preempted run" not in out
    runs = sorted(p for p in (tmp_path / "outputs" / "rerun" / "runs").iterdir() if (p / "summary.json").exists())
    assert len(runs) == 2
    fresh = json.loads((runs[-1] / "summary.json").read_text())
    assert fresh["resumed_from"] is None and fresh["global_step"] == 12
