from __future__ import annotations

import pytest
import torch

from trellis2.flow import DEFAULT_P_UNCOND, NullCondition, batch_cat, cfg_dropout, null_condition_like


def test_dropout_rate_is_the_official_ten_percent_and_dropped_rows_are_exact_zeros():
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(100_000, 2, 3, generator=g) + 5.0
    out, dropped = cfg_dropout(cond, generator=torch.Generator().manual_seed(1))
    rate = dropped.float().mean().item()
    print(f"\nCFG dropout rate over 1e5 draws: {rate:.4f} (p = {DEFAULT_P_UNCOND})")
    assert abs(rate - 0.1) < 0.01
    assert out.shape == cond.shape
    assert bool((out[dropped] == 0).all())
    assert torch.equal(out[~dropped], cond[~dropped])


def test_dict_conditions_share_one_decision_per_sample():
    g = torch.Generator().manual_seed(2)
    cond = {"image": torch.randn(1000, 4, 2, generator=g) + 3, "pooled": torch.randn(1000, 5, generator=g) + 3}
    out, dropped = cfg_dropout(cond, p=0.5, generator=torch.Generator().manual_seed(3))
    for key in cond:
        rows_zero = (out[key].reshape(1000, -1) == 0).all(dim=1)
        assert torch.equal(rows_zero, dropped)
    assert 400 < int(dropped.sum()) < 600


def test_learned_null_replaces_the_dropped_rows_and_receives_gradients():
    null = NullCondition([2, 3])
    with torch.no_grad():
        null.embedding.copy_(torch.arange(6.0).reshape(2, 3))
    cond = torch.randn(64, 2, 3)
    out, dropped = cfg_dropout(cond, p=0.5, generator=torch.Generator().manual_seed(4), null=null)
    assert 0 < int(dropped.sum()) < 64
    assert torch.equal(out[dropped], null.embedding.detach().expand(int(dropped.sum()), 2, 3))
    out.sum().backward()
    assert torch.equal(null.embedding.grad, torch.full((2, 3), float(dropped.sum())))
    assert torch.equal(null_condition_like(cond, null), null.embedding.detach().expand(64, 2, 3))
    with pytest.raises(ValueError, match="does not match"):
        null_condition_like(torch.zeros(4, 3, 3), null)


def test_dict_null_condition_and_edge_probabilities():
    null = NullCondition({"a": [2], "b": [1, 3]})
    cond = {"a": torch.ones(5, 2), "b": torch.ones(5, 1, 3)}
    like = null_condition_like(cond, null)
    assert like["a"].shape == (5, 2) and like["b"].shape == (5, 1, 3)
    same, dropped = cfg_dropout(cond, p=0.0)
    assert not dropped.any() and torch.equal(same["a"], cond["a"])
    none, dropped = cfg_dropout(cond, p=1.0)
    assert dropped.all() and not none["b"].any()
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        cfg_dropout(cond["a"], p=1.5)


def test_batch_cat_expands_a_single_null_and_checks_shapes():
    c = torch.randn(3, 4, 2)
    both = batch_cat(c, torch.zeros(1, 4, 2))
    assert both.shape == (6, 4, 2) and torch.equal(both[:3], c) and not both[3:].any()
    assert batch_cat(None, None) is None
    with pytest.raises(ValueError, match="cannot batch"):
        batch_cat(c, torch.zeros(3, 5, 2))
    with pytest.raises(TypeError, match="batched_cfg=False"):
        batch_cat(c, None)
