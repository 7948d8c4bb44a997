"""LoRA adapters through peft on the flow DiTs: zero-initialised adapters leave the output unchanged, PEFT itself
loads the adapter files into the same base and gives the same output, merged weights give the adapted output,
the base hash tells bases apart, and targets that match nothing are refused with the names that would."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from peft import PeftModel
from safetensors.torch import save_file

from trellis2.models import build, load_model
from trellis2.models.adapters import (add_lora, base_hash, check_targets, merge_adapter, read_adapter_metadata,
                                      write_adapter)
from trellis2.models.finetune import LORA_TARGETS, TARGET_GROUPS, FinetuneError, check_finetune
from trellis2.models.weights import EXPORT_FORMAT

pytestmark = pytest.mark.usefixtures("one_torch_thread")

COND, R = 16, 4


def _spec(**changes):
    return check_finetune({"mode": "lora", "rank": 4, "alpha": 8, "dropout": 0.0, "targets": ["attention"], **changes})


def _base(seed: int = 0) -> torch.nn.Module:
    """A tiny dense DiT with non-degenerate weights (the official init zeroes the head and the modulation)."""
    model = build("ss_flow", preset="tiny", cond_channels=COND, resolution=R)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (p.shape[-1] ** -0.5 if p.dim() >= 2 else 0.1))
    return model.eval()


def _inputs():
    g = torch.Generator().manual_seed(3)
    return (torch.randn(2, 8, R, R, R, generator=g), torch.tensor([250.0, 900.0]), torch.randn(2, 5, COND, generator=g))


def _train_adapters(model: torch.nn.Module, keys: dict[str, str]) -> dict[str, torch.Tensor]:
    """Give every adapter tensor values (as training would); returns the adapter file state."""
    params = dict(model.named_parameters())
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for name in keys:
            params[name].copy_(0.05 * torch.randn(params[name].shape, generator=g))
    return {file_key: params[name].detach().clone() for name, file_key in keys.items()}


def test_zero_initialised_adapters_give_the_base_output_and_only_they_train():
    model = _base()
    x, t, cond = _inputs()
    before = model(x, t, cond)
    keys = add_lora(model, _spec(targets=["attention", "mlp", "adaln"]))
    assert torch.equal(model(x, t, cond), before)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == set(keys) and trainable and all("lora_" in n for n in trainable)
    assert all(p.dtype == torch.float32 for n, p in model.named_parameters() if n in trainable)
    blocks = len(model.blocks)
    for target in LORA_TARGETS:  # an A and a B per matched layer
        per_target = [n for n in trainable if f".{target}.lora_" in n or n.startswith(f"{target}.lora_")]
        assert len(per_target) == 2 * (1 if target == "adaLN_modulation.1" else blocks), target


def test_adapters_on_a_bf16_base_are_fp32():
    model = _base().to(torch.bfloat16)
    keys = add_lora(model, _spec())
    params = dict(model.named_parameters())
    assert {params[n].dtype for n in keys} == {torch.float32}
    assert params["blocks.0.self_attn.to_qkv.base_layer.weight"].dtype == torch.bfloat16


def test_peft_loads_the_adapter_files_into_the_same_base(tmp_path):
    base = _base()
    fresh = copy.deepcopy(base)
    keys = add_lora(base, _spec())
    state = _train_adapters(base, keys)
    x, t, cond = _inputs()
    adapted = base(x, t, cond)
    assert not torch.allclose(adapted, fresh(x, t, cond), atol=1e-4)  # the adapters change the output
    write_adapter(tmp_path, state, _spec(), {"stage": "ss_flow", "base_hash": base_hash(fresh), "steps": 7})
    assert json.loads((tmp_path / "adapter_config.json").read_text())["r"] == 4
    assert read_adapter_metadata(tmp_path)["steps"] == 7
    loaded = PeftModel.from_pretrained(fresh, str(tmp_path)).eval()
    assert torch.allclose(loaded(x, t, cond), adapted, atol=1e-6, rtol=0)


def test_merged_weights_give_the_adapted_output(tmp_path):
    base = _base()
    digest = base_hash(base)
    save_file({k: v.contiguous() for k, v in base.state_dict().items()}, str(tmp_path / "base.safetensors"))
    config = {"format": EXPORT_FORMAT, "model": {"name": "ss_flow", "preset": "tiny", "cond_channels": COND,
                                                 "resolution": R}, "weights": "ema"}
    (tmp_path / "base.json").write_text(json.dumps(config))
    assert base_hash(load_model(tmp_path / "base.safetensors")) == digest
    keys = add_lora(base, _spec(targets=["attention", "mlp"]))
    state = _train_adapters(base, keys)
    write_adapter(tmp_path / "adapter", state, _spec(targets=["attention", "mlp"]), {"base_hash": digest})
    written = merge_adapter(tmp_path / "base.json", tmp_path / "adapter", tmp_path / "out" / "merged")
    assert sorted(p.name for p in written) == ["merged.json", "merged.safetensors"]
    merged = load_model(tmp_path / "out" / "merged.safetensors").eval()
    x, t, cond = _inputs()
    assert (merged(x, t, cond) - base(x, t, cond)).abs().max().item() <= 1e-5
    assert set(merged.state_dict()) == set(load_model(tmp_path / "base.json").state_dict())

    other = _base(seed=1)  # another base: refused unless asked
    save_file({k: v.contiguous() for k, v in other.state_dict().items()}, str(tmp_path / "other.safetensors"))
    (tmp_path / "other.json").write_text(json.dumps(config))
    with pytest.raises(FinetuneError, match="other base weights"):
        merge_adapter(tmp_path / "other.json", tmp_path / "adapter", tmp_path / "out" / "x")
    merge_adapter(tmp_path / "other.json", tmp_path / "adapter", tmp_path / "out" / "x", check_base=False)


def test_base_hash_tells_weights_apart():
    a, b = _base(), _base()
    assert base_hash(a) == base_hash(b)
    with torch.no_grad():
        b.blocks[1].mlp.mlp[2].weight[0, 0] += 1e-3
    assert base_hash(a) != base_hash(b)


def test_a_target_that_matches_nothing_lists_what_would():
    mlp = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    with pytest.raises(FinetuneError) as info:
        check_targets(mlp, ["self_attn.to_qkv"])
    assert "none" in str(info.value) and "its linear layers: 0, 2" in str(info.value)
    model = build("ss_flow", preset="tiny", cond_channels=COND, resolution=R)
    for name in LORA_TARGETS:
        assert check_targets(model, [name])[name]
    with pytest.raises(FinetuneError, match="blocks.*.self_attn.to_qkv"):
        check_targets(torch.nn.ModuleDict({"blocks": torch.nn.ModuleList([model.blocks[0]])}), ["adaLN_modulation.1"])


@pytest.mark.parametrize("changes, message", [
    ({"rank": 0}, "rank=0"), ({"rank": -2}, "rank=-2"), ({"alpha": 0}, "alpha"), ({"dropout": 1.0}, "dropout"),
    ({"targets": ["to_qkv"]}, "unknown target 'to_qkv'"), ({"targets": []}, "non-empty"),
])
def test_bad_lora_settings_are_refused(changes, message):
    with pytest.raises(FinetuneError, match=message):
        _spec(**changes)


def test_groups_expand_in_order_without_repeats():
    assert _spec(targets=["attention", "self_attn.to_qkv", "adaln"])["targets"] == [
        *TARGET_GROUPS["attention"], "adaLN_modulation.1"]
