"""tools/merge_lora.py BASE ADAPTER OUT: merged full weights in the base's layout that give the adapted output;
a base the adapters were not trained on exits 2."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from trellis2.models import build, load_model
from trellis2.models.adapters import add_lora, base_hash, write_adapter
from trellis2.models.finetune import check_finetune
from trellis2.models.weights import EXPORT_FORMAT

TOOL = Path(__file__).resolve().parents[2] / "tools" / "merge_lora.py"
CONFIG = {"name": "shape_flow", "preset": "tiny", "cond_channels": 16}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tool():
    spec = importlib.util.spec_from_file_location("merge_lora", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _export(model: torch.nn.Module, path: Path) -> None:
    """``path.safetensors`` (bf16, as the release stores it) + ``path.json`` of ``model``."""
    save_file({k: v.to(torch.bfloat16).contiguous() for k, v in model.state_dict().items()}, str(path.with_suffix(".safetensors")))
    path.with_suffix(".json").write_text(json.dumps({"format": EXPORT_FORMAT, "model": CONFIG, "weights": "ema"}))


def _random_weights(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (p.shape[-1] ** -0.5 if p.dim() >= 2 else 0.1))
    return model


def test_merge_writes_the_base_layout_and_refuses_another_base(tmp_path, capsys):
    _export(_random_weights(build(**CONFIG), 0), tmp_path / "base")
    base = load_model(tmp_path / "base.safetensors")  # the bf16 weights, in the fp32 model
    spec = check_finetune({"mode": "lora", "rank": 2, "alpha": 4, "dropout": 0.0, "targets": ["attention", "adaln"]})
    digest = base_hash(base)
    keys = add_lora(base, spec)
    params = dict(base.named_parameters())
    with torch.no_grad():
        for name in keys:
            params[name].normal_(0, 0.05)
    write_adapter(tmp_path / "adapter", {k: params[n] for n, k in keys.items()}, spec, {"base_hash": digest})

    assert _tool().main([str(tmp_path / "base.safetensors"), str(tmp_path / "adapter"), str(tmp_path / "merged")]) == 0
    merged, original = load_file(str(tmp_path / "merged.safetensors")), load_file(str(tmp_path / "base.safetensors"))
    assert {k: v.dtype for k, v in merged.items()} == {k: v.dtype for k, v in original.items()}
    assert (tmp_path / "merged.json").read_text() == (tmp_path / "base.json").read_text()
    changed = {k for k in merged if not torch.equal(merged[k], original[k])}
    assert changed and all(".to_" in k or k.startswith("adaLN_modulation.1.") for k in changed)

    _export(_random_weights(build(**CONFIG), 1), tmp_path / "other")
    assert _tool().main([str(tmp_path / "other.json"), str(tmp_path / "adapter"), str(tmp_path / "x")]) == 2
    assert "other base weights" in capsys.readouterr().err
    assert not (tmp_path / "x.safetensors").exists()
