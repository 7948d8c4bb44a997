"""FSDP (``trainer=fsdp``) on two CPU processes over gloo with the tiny ``ss_flow`` experiment (fp32):

- the per-step training loss equals DDP's (same seed, same data order) to 1e-5 over 5 steps;
- an FSDP checkpoint (full file) resumes under FSDP (with ``state_dict_type=sharded``, so the resumed
  run writes sharded directories) at its step with its weights: the first resumed step's loss equals
  the uninterrupted run's, and training continues to the same step count. The later steps of the
  resumed run are NOT yet identical to the uninterrupted run (about 2e-3 apart in loss at the next
  step): see docs/training.md, FSDP;
- full and sharded FSDP checkpoints load into a single-process model and export to safetensors with
  the model's own key names (no FSDP wrapper segments).
"""

from __future__ import annotations

import contextlib
import csv
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from spine_helpers import subprocess_env
from trellis2.train import CONFIG_DIR, ConfigError, _fsdp_block_set
from trellis2.models.dit import DiTBlock
from trellis2.utils.fsdp import clean_name
from trellis2.utils.weights import EMA_STATE_KEY, export_checkpoint, load_exported_model, read_checkpoint

RUN_TIMEOUT_S = 400


def _descendants(pid: int) -> list[int]:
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


def _strategy_override(trainer: str, **changes: str) -> str:
    """``trainer.strategy={...}`` from conf/trainer/<trainer>.yaml: `debug=fast` sets `strategy: auto` over
    the trainer group's strategy, and only the command line comes after it."""
    spec = dict(OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / "trainer" / f"{trainer}.yaml").strategy))
    spec.update(changes)
    items = ",".join(f"{k}:{'null' if v is None else str(v).lower() if isinstance(v, bool) else v}" for k, v in spec.items())
    return "trainer.strategy={" + items + "}"


def _train(tmp: Path, name: str, trainer: str, *extra: str, **strategy: str) -> Path:
    """Two CPU processes (Lightning's launcher) of the tiny ss_flow run; returns its run directory."""
    log_dir = tmp / name
    args = [
        "+experiment=ss_flow", "debug=fast", f"trainer={trainer}", _strategy_override(trainer, **strategy),
        "trainer/precision=fp32", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.max_steps=5",
        "trainer.limit_val_batches=0", "callbacks.model_checkpoint.every_n_train_steps=2",
        f"paths.log_dir={log_dir}", f"paths.data_dir={tmp / 'data'}", "hydra.run.dir=" + str(log_dir / "run"), *extra,
    ]
    proc = subprocess.Popen([sys.executable, "-m", "trellis2.train", *args], cwd=tmp, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out = proc.communicate(timeout=RUN_TIMEOUT_S)[0]
    except subprocess.TimeoutExpired:
        for pid in [*_descendants(proc.pid), proc.pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        pytest.fail(f"{name}: did not finish in {RUN_TIMEOUT_S} s:\n{proc.communicate()[0][-4000:]}")
    assert proc.returncode == 0, f"{name}:\n{out[-6000:]}"
    return log_dir / "run"


def _losses(run_dir: Path) -> dict[int, float]:
    (metrics,) = run_dir.glob("csv/*/metrics.csv")
    with open(metrics) as f:
        return {int(r["step"]): float(r["train/loss"]) for r in csv.DictReader(f) if r.get("train/loss")}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fsdp")
    ddp = _train(tmp, "ddp", "ddp")
    fsdp = _train(tmp, "fsdp", "fsdp")
    # resume from the uninterrupted run's step-2 checkpoint, saving sharded checkpoints from then on
    resumed = _train(tmp, "resumed", "fsdp", f"ckpt_path={fsdp / 'checkpoints' / 'step00000002.ckpt'}",
                     state_dict_type="sharded")
    return {"ddp": ddp, "fsdp": fsdp, "resumed": resumed, "tmp": tmp}


@pytest.mark.slow
def test_fsdp_loss_equals_ddp_loss_over_five_steps(runs):
    ddp, fsdp = _losses(runs["ddp"]), _losses(runs["fsdp"])
    assert len(ddp) == 5 and sorted(ddp) == sorted(fsdp)
    for step in ddp:
        assert abs(ddp[step] - fsdp[step]) <= 1e-5, (step, ddp[step], fsdp[step])
    # the weights after 5 steps agree too (DDP's file vs FSDP's consolidated full state dict)
    a = read_checkpoint(runs["ddp"] / "checkpoints" / "step00000004.ckpt")
    b = read_checkpoint(runs["fsdp"] / "checkpoints" / "step00000004.ckpt")
    assert sorted(a["state_dict"]) == sorted(b["state_dict"])
    for key, value in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][key], value, rtol=0, atol=1e-5, msg=key)
    for key, value in a[EMA_STATE_KEY].items():
        torch.testing.assert_close(b[EMA_STATE_KEY][key], value, rtol=0, atol=1e-5, msg=key)


@pytest.mark.slow
def test_fsdp_checkpoint_resumes_under_fsdp(runs):
    sharded_path = runs["resumed"] / "checkpoints" / "step00000004.ckpt"
    assert sharded_path.is_dir()  # torch.distributed.checkpoint files, one shard per rank
    got = read_checkpoint(sharded_path)
    want = read_checkpoint(runs["fsdp"] / "checkpoints" / "step00000004.ckpt")
    assert got["global_step"] == want["global_step"] == 4
    assert len(got["optimizer_states"]) == 1 and got["optimizer_states"][0]["state"]
    assert sorted(got["state_dict"]) == sorted(want["state_dict"])
    assert sorted(got[EMA_STATE_KEY]) == sorted(want[EMA_STATE_KEY])
    # the resumed run trained steps 2..4 only; its first step ran on the restored weights
    got_losses, want_losses = _losses(runs["resumed"]), _losses(runs["fsdp"])
    assert sorted(got_losses) == [2, 3, 4]
    assert got_losses[2] == pytest.approx(want_losses[2], abs=1e-6)
    # (the EMA is not compared numerically: with its warm-up it follows the weights, which drift after a
    # resume under FSDP, the open issue in docs/training.md)
    start = read_checkpoint(runs["fsdp"] / "checkpoints" / "step00000002.ckpt")
    assert any(not torch.equal(start["state_dict"][k], v) for k, v in got["state_dict"].items())


@pytest.mark.slow
@pytest.mark.parametrize("which", ["fsdp", "resumed"])  # a full file, a sharded directory
def test_fsdp_checkpoint_exports_and_loads_into_a_single_process_model(runs, which, tmp_path):
    ckpt = runs[which] / "checkpoints" / "step00000004.ckpt"
    checkpoint = read_checkpoint(ckpt)
    assert not [k for k in checkpoint["state_dict"] if clean_name(k) != k]
    written = export_checkpoint(ckpt, tmp_path)
    assert (tmp_path / "model.safetensors") in written
    model = load_exported_model(tmp_path / "model.safetensors")  # strict: every key of the DiT, nothing else
    state = model.state_dict()
    for key, value in checkpoint[EMA_STATE_KEY].items():
        if key.startswith("model."):
            torch.testing.assert_close(state[key[len("model."):]], value, rtol=0, atol=0, msg=key)


def test_fsdp_block_names():
    assert _fsdp_block_set("auto_wrap_policy", "dit_block") == {DiTBlock}
    assert _fsdp_block_set("auto_wrap_policy", None) is None
    with pytest.raises(ConfigError, match="activation_checkpointing_policy.*unknown block"):
        _fsdp_block_set("activation_checkpointing_policy", "dit_blok")


def test_wrapper_segments_are_dropped_from_names():
    assert clean_name("model._fsdp_wrapped_module.blocks.0._checkpoint_wrapped_module.mlp.mlp.0.weight") == \
        "model.blocks.0.mlp.mlp.0.weight"
    assert clean_name("model.blocks.0.mlp.mlp.0.weight") == "model.blocks.0.mlp.mlp.0.weight"


def test_a_directory_that_is_not_a_sharded_checkpoint_is_named(tmp_path):
    (tmp_path / "last.ckpt").mkdir()
    with pytest.raises(FileNotFoundError, match="last.ckpt is a directory but not a sharded FSDP checkpoint"):
        read_checkpoint(tmp_path / "last.ckpt")
