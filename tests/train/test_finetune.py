"""``finetune=lora``: settings that cannot work stop with status 2 before any work; a run trains the adapters only
(base frozen, optimizer/EMA/checkpoint hold adapters only), writes PEFT adapter files at its end (the same as
``tools/export_weights.py`` exports from its checkpoint), resumes after SIGTERM bit for bit, and refuses to resume
on other base weights."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from spine_helpers import sigterm_at, start_with_hooks, subprocess_env
from trellis2.models.adapters import read_adapter_metadata
from trellis2.models.finetune import TARGET_GROUPS
from trellis2.models.weights import EMA_STATE_KEY, read_checkpoint
from trellis2.train.build import build
from trellis2.train.checks import precheck
from trellis2.train.config import compose_config, to_plain
from trellis2.train.run import run, train

REPO = Path(__file__).resolve().parents[2]
FLOW_EXPERIMENTS = ["ss_flow", "shape_flow_512", "shape_flow_1024", "material_flow_512", "material_flow_1024"]
LORA = ["+experiment=ss_flow", "debug=fast", "finetune=lora", "finetune.rank=4"]


def _export_tool():
    spec = importlib.util.spec_from_file_location("export_weights", REPO / "tools" / "export_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("override, message", [
    ("finetune.rank=0", "rank=0"),
    ("finetune.rank=-1", "rank=-1"),
    ("finetune.targets=[self_attn.to_qkv,attn]", "unknown target 'attn'; known module names: self_attn.to_qkv"),
    ("trainer/precision=bf16_true", "adapters in fp32"),
])
def test_bad_settings_fail_the_start_up_check(override, message):
    error = precheck(["+experiment=shape_flow_512", "finetune=lora", override])
    assert error is not None and message in error


def test_the_start_up_check_passes_lora_and_the_plain_modes():
    assert precheck(["+experiment=shape_flow_512", "finetune=lora", "finetune.targets=[attention,mlp,adaln]"]) is None
    assert precheck(["+experiment=shape_flow_512", "finetune=full"]) is None
    assert precheck(["+experiment=shape_flow_512"]) is None


def test_a_bad_rank_exits_2_from_the_command_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "trellis2.train", "+experiment=ss_flow", "finetune=lora",
                           "finetune.rank=0"], cwd=tmp_path, env=subprocess_env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "finetune: rank=0" in proc.stderr


def test_lora_on_a_model_without_its_targets_exits_2_before_training(tmp_path, capsys):
    assert run(compose_config(["+experiment=toy", "debug=fast", "finetune=lora"], output_dir=tmp_path)) == 2
    err = capsys.readouterr().err
    assert "matches no linear layer" in err and "its linear layers:" in err
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / "summary.json").exists()


def _base_weights(tmp_path: Path, name: str, seed: int) -> Path:
    """Weights for the `model` export of the tiny ss_flow run (``init_from=<file>``)."""
    cfg = compose_config(LORA, output_dir=tmp_path / "unused")
    model = build(cfg)["system"].model
    g = torch.Generator().manual_seed(seed)
    state = {k: (v.detach() + 0.01 * torch.randn(v.shape, generator=g)).contiguous() for k, v in model.named_parameters()}
    path = tmp_path / f"{name}.safetensors"
    save_file(state, str(path))
    return path


def test_only_the_adapters_train(tmp_path):
    torch.set_num_threads(1)
    cfg = compose_config([*LORA, "trainer.max_steps=3"], output_dir=tmp_path)
    parts = build(cfg)
    system = parts["system"]
    # a trained base: the official initialisation's zero output layer would give the adapters no gradient
    system.load_initial_weights(_base_weights(tmp_path, "base", 0))
    system.add_adapters(to_plain(cfg.finetune), stage="ss_flow")
    before = {n: p.detach().clone() for n, p in system.named_parameters()}
    adapter_keys = {k for entry in system.adapters.values() for k in entry["keys"]}
    assert {n for n, p in system.named_parameters() if p.requires_grad} == adapter_keys
    parts["trainer"].fit(system, datamodule=parts["datamodule"])
    after = dict(system.named_parameters())
    assert all(torch.equal(after[n], v) for n, v in before.items() if n not in adapter_keys)  # the base is frozen
    assert any(not torch.equal(after[n], before[n]) for n in adapter_keys if ".lora_B." in n)  # B starts at 0
    optimizer = parts["trainer"].optimizers[0]
    assert {id(p) for g in optimizer.param_groups for p in g["params"]} == {id(after[n]) for n in adapter_keys}
    checkpoint = read_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    assert set(checkpoint["state_dict"]) == adapter_keys == set(checkpoint[EMA_STATE_KEY])
    assert len(checkpoint["optimizer_states"][0]["state"]) == len(adapter_keys)


def _assert_same_adapters(a: Path, b: Path) -> None:
    x, y = load_file(str(a / "adapter_model.safetensors")), load_file(str(b / "adapter_model.safetensors"))
    assert sorted(x) == sorted(y) and x
    assert all(torch.equal(x[k], y[k]) for k in x)
    assert (a / "adapter_config.json").read_text() == (b / "adapter_config.json").read_text()


@pytest.mark.parametrize("experiment", FLOW_EXPERIMENTS)
def test_every_flow_experiment_fine_tunes_with_lora(experiment, tmp_path):
    torch.set_num_threads(1)
    run_dir = tmp_path / "run"
    cfg = compose_config([f"+experiment={experiment}", "debug=fast", "finetune=lora", "finetune.rank=4",
                          "finetune.targets=[attention,mlp]"], output_dir=run_dir)
    summary = train(cfg)
    assert summary["status"] == "finished" and summary["global_step"] == 2
    folder = run_dir / "adapters" / "model"
    assert sorted(Path(p).name for p in summary["adapters"]) == ["adapter_config.json", "adapter_model.safetensors"]
    meta = read_adapter_metadata(folder)
    assert meta["rank"] == 4 and meta["steps"] == 2 and meta["weights"] == "ema"
    assert meta["targets"] == [*TARGET_GROUPS["attention"], *TARGET_GROUPS["mlp"]] and len(meta["base_hash"]) == 32
    assert meta["stage"] == cfg.system.name
    checkpoint = read_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    assert checkpoint["state_dict"] and all(".lora_" in k for k in checkpoint["state_dict"])
    # the export tool writes the same files from the run's checkpoint
    assert _export_tool().main([str(run_dir / "checkpoints" / "last.ckpt"), str(tmp_path / "exported")]) == 0
    _assert_same_adapters(tmp_path / "exported" / "adapters" / "model", folder)


def test_a_resume_on_other_base_weights_exits_2(tmp_path, capsys):
    torch.set_num_threads(1)
    base, other = _base_weights(tmp_path, "base", 0), _base_weights(tmp_path, "other", 1)
    run_dir = tmp_path / "run"
    assert run(compose_config([*LORA, f"init_from={base}"], output_dir=run_dir)) == 0
    capsys.readouterr()
    assert run(compose_config([*LORA, f"init_from={other}", "trainer.max_steps=4"], output_dir=run_dir)) == 2
    assert "trained on other base weights" in capsys.readouterr().err
    assert run(compose_config([*LORA, f"init_from={base}", "trainer.max_steps=4"], output_dir=run_dir)) == 0


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_sigterm_then_resume_with_lora_matches_an_uninterrupted_run(tmp_path):
    base = _base_weights(tmp_path, "base", 0)
    args = [*LORA, f"init_from={base}", "trainer.max_steps=6", "callbacks.ema.decay=0.9",
            "callbacks.model_checkpoint.every_n_train_steps=2"]
    reference, interrupted = tmp_path / "reference", tmp_path / "interrupted"
    ref = start_with_hooks([*args, f"hydra.run.dir={reference}"], cwd=tmp_path)  # makes the data first
    assert ref.wait(timeout=600) == 0, ref.communicate()[0][-3000:]
    sigterm_at(args, interrupted, 3, tmp_path)
    rerun = start_with_hooks([*args, f"hydra.run.dir={interrupted}"], cwd=tmp_path)
    out = rerun.communicate(timeout=600)[0]
    assert rerun.returncode == 0, out[-3000:]
    got = read_checkpoint(interrupted / "checkpoints" / "last.ckpt")
    want = read_checkpoint(reference / "checkpoints" / "last.ckpt")
    assert got["global_step"] == want["global_step"] == 6
    for part in ("state_dict", EMA_STATE_KEY):
        assert sorted(got[part]) == sorted(want[part]) and all(".lora_" in k for k in want[part])
        for key, value in want[part].items():
            assert torch.equal(got[part][key], value), (part, key)
    got_opt, want_opt = got["optimizer_states"][0]["state"], want["optimizer_states"][0]["state"]
    assert sorted(got_opt) == sorted(want_opt)
    for index, state in want_opt.items():
        for name, value in state.items():
            assert torch.equal(got_opt[index][name], value), (index, name)
    _assert_same_adapters(interrupted / "adapters" / "model", reference / "adapters" / "model")
