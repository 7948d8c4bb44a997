"""FSDP (``trainer=fsdp``) on two CPU processes over gloo with the tiny ``ss_flow`` experiment (fp32):

- the per-step training loss equals DDP's (same seed, same data order) to 1e-5 over 6 steps;
- an FSDP checkpoint (full file, saved on an epoch's last batch: the tiny run has one batch per epoch)
  resumes under FSDP (with ``state_dict_type=sharded``, so the resumed run writes sharded directories)
  exactly: every resumed step's loss, and the final weights, EMA and AdamW moments, equal the
  uninterrupted run's to 1e-6 (the full file's optimizer state is gathered so that ``exp_avg``
  survives on a CPU, and the data loader goes on with the next epoch);
- with LoRA adapters (frozen and trainable parameters in each FSDP unit) the loss equals DDP's too, and the
  checkpoints hold the same adapters;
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
from safetensors.torch import save_file

from spine_helpers import subprocess_env
from trellis2.callbacks.fsdp import clean_name
from trellis2.models import load_model
from trellis2.models.dit import DiTBlock, SSFlowDiT
from trellis2.models.weights import EMA_STATE_KEY, export_checkpoint, read_checkpoint
from trellis2.train.build import fsdp_block_set
from trellis2.train.config import CONFIG_DIR, ConfigError, compose_config, to_plain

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
        "trainer/precision=fp32", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.max_steps=6",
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


FINAL = "step00000006.ckpt"  # every_n_train_steps=2: the checkpoint after the last of the 6 steps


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
def test_fsdp_loss_equals_ddp_loss_over_six_steps(runs):
    ddp, fsdp = _losses(runs["ddp"]), _losses(runs["fsdp"])
    assert len(ddp) == 6 and sorted(ddp) == sorted(fsdp)
    for step in ddp:
        assert abs(ddp[step] - fsdp[step]) <= 1e-5, (step, ddp[step], fsdp[step])
    # the weights after 6 steps agree too (DDP's file vs FSDP's consolidated full state dict)
    a = read_checkpoint(runs["ddp"] / "checkpoints" / FINAL)
    b = read_checkpoint(runs["fsdp"] / "checkpoints" / FINAL)
    assert sorted(a["state_dict"]) == sorted(b["state_dict"])
    for key, value in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][key], value, rtol=0, atol=1e-5, msg=key)
    for key, value in a[EMA_STATE_KEY].items():
        torch.testing.assert_close(b[EMA_STATE_KEY][key], value, rtol=0, atol=1e-5, msg=key)


@pytest.mark.slow
def test_fsdp_loss_equals_ddp_loss_with_lora(tmp_path):
    """LoRA under FSDP: each DiT block (one FSDP unit) holds frozen base and trainable adapter parameters."""
    # a base with a non-zero output layer (the official initialisation's zero head gives the adapters no gradient)
    model = load_model(to_plain(compose_config(["+experiment=ss_flow", "debug=fast"], output_dir=tmp_path / "cfg").model))
    g = torch.Generator().manual_seed(0)
    save_file({k: (v.detach() + 0.01 * torch.randn(v.shape, generator=g)).contiguous()
               for k, v in model.named_parameters()}, str(tmp_path / "base.safetensors"))
    lora = ("finetune=lora", "finetune.rank=4", "finetune.targets=[attention,mlp]", f"init_from={tmp_path / 'base.safetensors'}")
    ddp, fsdp = _train(tmp_path, "ddp_lora", "ddp", *lora), _train(tmp_path, "fsdp_lora", "fsdp", *lora)
    ddp_losses, fsdp_losses = _losses(ddp), _losses(fsdp)
    assert len(ddp_losses) == 6 and sorted(ddp_losses) == sorted(fsdp_losses)
    for step in ddp_losses:
        assert abs(ddp_losses[step] - fsdp_losses[step]) <= 1e-5, (step, ddp_losses[step], fsdp_losses[step])
    a, b = read_checkpoint(ddp / "checkpoints" / FINAL), read_checkpoint(fsdp / "checkpoints" / FINAL)
    assert sorted(a["state_dict"]) == sorted(b["state_dict"]) and all(".lora_" in k for k in a["state_dict"])
    for part in ("state_dict", EMA_STATE_KEY):
        for key, value in a[part].items():
            torch.testing.assert_close(b[part][key], value, rtol=0, atol=1e-5, msg=f"{part} {key}")
    assert any(a["state_dict"][k].abs().max() > 0 for k in a["state_dict"] if ".lora_B." in k)  # they trained
    for run_dir in (ddp, fsdp):
        assert (run_dir / "adapters" / "model" / "adapter_model.safetensors").is_file()


def _moments_by_name(checkpoint: dict) -> dict[str, dict[str, torch.Tensor]]:
    """AdamW's state per parameter name: a full file keys it by parameter id (the model's parameter order,
    that of its state_dict without the buffers), a consolidated sharded directory by name."""
    state = checkpoint["optimizer_states"][0]["state"]
    if all(isinstance(k, str) for k in state):
        return state
    names = [k for k in checkpoint["state_dict"] if k in checkpoint[EMA_STATE_KEY]]  # the trainable parameters
    assert sorted(state) == list(range(len(names)))
    return {names[i]: s for i, s in state.items()}


@pytest.mark.slow
def test_fsdp_checkpoint_resumes_under_fsdp_exactly(runs):
    final = runs["resumed"] / "checkpoints" / FINAL
    assert final.is_dir()  # torch.distributed.checkpoint files, one shard per rank
    got = read_checkpoint(final)
    want = read_checkpoint(runs["fsdp"] / "checkpoints" / FINAL)
    assert got["global_step"] == want["global_step"] == 6
    assert got["epoch"] == want["epoch"]
    # the resumed run trained steps 2..5, each with the uninterrupted run's loss
    got_losses, want_losses = _losses(runs["resumed"]), _losses(runs["fsdp"])
    assert sorted(got_losses) == [2, 3, 4, 5]
    for step, loss in got_losses.items():
        assert abs(loss - want_losses[step]) <= 1e-6, (step, loss, want_losses[step])
    # and ends with the same weights, EMA and AdamW moments (the full file's, gathered on a CPU, and the
    # sharded directory's)
    for part in ("state_dict", EMA_STATE_KEY):
        assert sorted(got[part]) == sorted(want[part])
        for key, value in want[part].items():
            torch.testing.assert_close(got[part][key], value, rtol=0, atol=1e-6, msg=f"{part} {key}")
    got_moments, want_moments = _moments_by_name(got), _moments_by_name(want)
    assert sorted(got_moments) == sorted(want_moments) and want_moments
    for name, state in want_moments.items():
        assert not torch.equal(state["exp_avg"], state["exp_avg_sq"]), name
        for key in ("step", "exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(got_moments[name][key].reshape(state[key].shape), state[key], rtol=0, atol=1e-6,
                                       msg=f"{name} {key}")
    # training moved the weights on from the checkpoint it resumed from
    start = read_checkpoint(runs["fsdp"] / "checkpoints" / "step00000002.ckpt")
    assert any(not torch.equal(start["state_dict"][k], v) for k, v in got["state_dict"].items())


@pytest.mark.slow
@pytest.mark.parametrize("which", ["fsdp", "resumed"])  # a full file, a sharded directory
def test_fsdp_checkpoint_exports_and_loads_into_a_single_process_model(runs, which, tmp_path):
    ckpt = runs[which] / "checkpoints" / FINAL
    checkpoint = read_checkpoint(ckpt)
    assert not [k for k in checkpoint["state_dict"] if clean_name(k) != k]
    written = export_checkpoint(ckpt, tmp_path)
    assert (tmp_path / "model.safetensors") in written
    model = load_model(tmp_path / "model.safetensors")  # strict: every key of the DiT, nothing else
    state = model.state_dict()
    for key, value in checkpoint[EMA_STATE_KEY].items():
        if key.startswith("model."):
            torch.testing.assert_close(state[key[len("model."):]], value, rtol=0, atol=0, msg=key)


def test_fsdp_blocks_are_the_ones_the_models_declare():
    dit = SSFlowDiT(resolution=4, in_channels=2, out_channels=2, model_channels=16, cond_channels=8, num_blocks=1,
                    num_heads=2, mlp_ratio=2.0)
    system = torch.nn.ModuleDict({"model": dit, "head": torch.nn.Linear(2, 2)})
    assert fsdp_block_set("auto_wrap_policy", "blocks", system) == {DiTBlock}
    assert fsdp_block_set("auto_wrap_policy", None, system) is None
    assert fsdp_block_set("auto_wrap_policy", "blocks", torch.nn.Linear(2, 2)) is None  # no blocks: one unit
    with pytest.raises(ConfigError, match="activation_checkpointing_policy.*unknown policy"):
        fsdp_block_set("activation_checkpointing_policy", "dit_blok", system)


def test_a_directory_that_is_not_a_sharded_checkpoint_is_named(tmp_path):
    (tmp_path / "last.ckpt").mkdir()
    with pytest.raises(FileNotFoundError, match="last.ckpt is a directory but not a sharded FSDP checkpoint"):
        read_checkpoint(tmp_path / "last.ckpt")
