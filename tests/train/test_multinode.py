"""Two "nodes" on loopback: ``torchrun --nnodes 2 --nproc-per-node 1`` with c10d rendezvous, gloo on
CPU. Both ranks train, end with identical parameters, and write into one pinned output directory."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from spine_helpers import subprocess_env


def _descendants(pid: int) -> list[int]:
    """Child processes of ``pid``, recursively (Linux /proc): torchrun starts each worker in a session
    of its own, so killing torchrun's process group would leave them running, holding the output pipe."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RetriedAfterHang(UserWarning):
    """The two-node test passed only on its retry: shown in the warnings summary of the test report."""


@pytest.mark.slow
@pytest.mark.timeout(400)  # two attempts of at most 120 s each, plus start-up
def test_two_nodes_on_loopback_train_identical_replicas_into_one_directory(tmp_path, record_property):
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    log_dir = tmp_path / "outputs"
    args = [
        "+experiment=toy",
        "trainer=ddp_multinode",
        "trainer.accelerator=cpu",
        "trainer.max_steps=6",
        "trainer.val_check_interval=3",
        "trainer.enable_progress_bar=false",
        "trainer.enable_model_summary=false",
        "callbacks.model_checkpoint.every_n_train_steps=3",
        f"paths.log_dir={log_dir}",
    ]
    # a normal run takes 10-15 s. Rarely (2 of ~25 runs, both inside a full suite run) both workers wait
    # for ever in init_process_group for the store torchrun's agent shares with them (c10d rendezvous,
    # TORCHELASTIC_USE_AGENT_STORE); such an attempt is killed and retried once on a fresh port, its
    # output kept as a warning
    stuck: list[str] = []
    for _attempt in range(2):
        shutil.rmtree(log_dir, ignore_errors=True)
        port = _free_port()
        nodes = [
            subprocess.Popen(
                [torchrun, "--nnodes", "2", "--nproc-per-node", "1", "--rdzv-backend", "c10d",
                 "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "spine-test", "-m", "trellis2.train", *args],
                cwd=tmp_path, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            )
            for _ in range(2)
        ]
        try:
            outputs = [node.communicate(timeout=120)[0] for node in nodes]
            break
        except subprocess.TimeoutExpired:
            for node in nodes:
                for pid in [*_descendants(node.pid), node.pid]:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
            stuck.append("\n----\n".join(node.communicate()[0][-3000:] for node in nodes))
    else:
        pytest.fail("torchrun nodes did not finish in 120 s, twice:\n" + "\n====\n".join(stuck))
    if stuck:  # passed on the retry: say so in the test report, not only in the log
        record_property("retried_after_hang", True)
        warnings.warn(RetriedAfterHang("first two-node attempt hung (killed after 120 s) and was retried; "
                                       "its output:\n" + stuck[0]))
    for node, out in zip(nodes, outputs):
        assert node.returncode == 0, out[-4000:]

    runs = list((log_dir / "toy" / "runs").iterdir())
    assert [r.name for r in runs] == ["torchrun-spine-test"]  # pinned by --rdzv-id, the same on both nodes
    run_dir = runs[0]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["global_step"] == 6
    assert summary["replica_world_size"] == 2 and summary["replica_max_abs_diff"] == 0.0
    # rank 0 alone writes: one log file, one csv log, one .hydra copy
    assert sorted(p.name for p in run_dir.iterdir()) == [
        ".hydra", "checkpoints", "config.yaml", "csv", "summary.json", "train.log"
    ]
    assert [p.name for p in (run_dir / "csv").iterdir()] == ["version_0"]
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 6
    # the run validated (rank 0 wrote the validation loss into the summary)
    assert "val/loss" in summary["metrics"]


@pytest.mark.slow
def test_lightning_launcher_pins_the_children_to_the_parents_directory(tmp_path):
    """`trainer=ddp` started plainly: Lightning re-executes the command for rank 1 with Hydra overrides."""
    result = subprocess.run(
        [sys.executable, "-m", "trellis2.train", "+experiment=toy", "trainer=ddp", "trainer.accelerator=cpu",
         "trainer.devices=2", "trainer.max_steps=4", "trainer.enable_progress_bar=false",
         "trainer.enable_model_summary=false", f"paths.log_dir={tmp_path / 'outputs'}"],
        cwd=tmp_path, env=subprocess_env(), capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    (run_dir,) = (tmp_path / "outputs" / "toy" / "runs").iterdir()  # a timestamp: single launch, one dir
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["replica_max_abs_diff"] == 0.0
    assert sorted(p.name for p in run_dir.glob("*.log")) == ["train.log"]  # the child wrote no log file
