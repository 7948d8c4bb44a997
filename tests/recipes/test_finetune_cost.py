"""The fine-tuning cost measurements: LoRA trains and saves a small share of what full fine-tuning does, and the
meta-device counts equal the counts of a real model."""

from __future__ import annotations

import pytest

from trellis2.models import build
from trellis2.models.adapters import add_lora
from trellis2.models.finetune import check_finetune
from trellis2.recipes.finetune_cost import finetune_cost, trainable_counts


def test_lora_keeps_a_small_share_of_the_optimizer_state_and_checkpoint(one_torch_thread):
    full = finetune_cost("full", preset="tiny", tokens=128, steps=1)
    lora = finetune_cost("lora_r8", preset="tiny", tokens=128, steps=1)
    assert full["trainable"] == full["total"] and lora["trainable"] < full["trainable"] / 10
    # AdamW keeps two fp32 moments per trainable value (+ a step count per tensor)
    assert 8 * lora["trainable"] <= lora["optimizer_state_bytes"] < 8 * lora["trainable"] + 4096
    assert lora["optimizer_state_bytes"] < 0.1 * full["optimizer_state_bytes"]
    assert lora["checkpoint_bytes"] < 0.1 * full["checkpoint_bytes"]
    assert lora["step_s"] > 0 and lora["peak_rss_mb"] > 0
    with pytest.raises(ValueError, match="method must be one of"):
        finetune_cost("lora_r7", preset="tiny")


def test_meta_device_counts_equal_a_real_models():
    counts = trainable_counts("shape_flow", preset="tiny", ranks=(4, 8), target_sets=(("attention",), ("mlp",)))
    assert counts["total"] == sum(p.numel() for p in build("shape_flow", preset="tiny").parameters())
    for row in counts["rows"]:
        net = build("shape_flow", preset="tiny")
        add_lora(net, check_finetune({"mode": "lora", "rank": row["rank"], "alpha": row["rank"], "dropout": 0.0,
                                      "targets": row["targets"]}))
        assert row["trainable"] == sum(p.numel() for p in net.parameters() if p.requires_grad), row
    by = {(tuple(r["targets"]), r["rank"]): r["trainable"] for r in counts["rows"]}
    assert by[(("attention",), 8)] == 2 * by[(("attention",), 4)]  # LoRA parameters grow linearly in the rank
