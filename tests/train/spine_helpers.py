"""Helpers for the training-spine tests: in-process runs and subprocess runs of ``trellis2.train``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def subprocess_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["OMP_NUM_THREADS"] = "1"  # the resume test compares runs bit for bit: same thread count everywhere
    env["WANDB_MODE"] = env.get("WANDB_MODE", "offline")
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "NODE_RANK", "SLURM_JOB_ID", "SLURM_PROCID", "SLURM_NTASKS",
                "TORCHELASTIC_RUN_ID", "TRELLIS2_RUN_ID"):
        env.pop(key, None)
    env.update(extra)
    return env


HOOKS_DIR = Path(__file__).resolve().parent


def start_with_hooks(args: list[str], *, cwd: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``trellis2.train`` in a subprocess that also registers the test hooks (spine_hooks.py)."""
    env = dict(env or subprocess_env())
    env["PYTHONPATH"] = os.pathsep.join([str(HOOKS_DIR), env["PYTHONPATH"]])
    code = "import spine_hooks; from trellis2.train.__main__ import main; main()"
    return subprocess.Popen(
        [sys.executable, "-c", code, *args], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def sigterm_at(args: list[str], run_dir: Path, step: int, tmp_path: Path) -> str:
    """Start a run, SIGTERM it once it reached ``step``; returns its output (exit status 143 asserted)."""
    marker = tmp_path / f"reached-{run_dir.name}"
    wait = f"+callbacks.wait={{name:test_wait_for_signal,step:{step},marker:{marker}}}"
    proc = start_with_hooks([*args, wait, f"hydra.run.dir={run_dir}"], cwd=tmp_path)
    deadline = time.monotonic() + 600
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert time.monotonic() < deadline, "the run never reached the pause step"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 143, out[-3000:]
    return out
