"""Elastic activation checkpointing: identical outputs/gradients for any k, saved-activation memory
falling with k, and the linear memory controller's choices."""

from __future__ import annotations

import pytest
import torch

from trellis2.models import build
from trellis2.models.dit import (LinearMemoryController, SavedTensorMeter, checkpoint_blocks_for_ratio,
                                 ratio_of_checkpoint_blocks)
from trellis2.sparse import SparseTensor

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # fast on a busy machine


def _batch(lengths, seed=0, grid=10):
    g = torch.Generator().manual_seed(seed)
    coords, feats = [], []
    for b, n in enumerate(lengths):
        idx = torch.randperm(grid ** 3, generator=g)[:n].sort().values
        coords.append(torch.stack([torch.full((n,), b), idx // grid ** 2, idx // grid % grid, idx % grid], 1))
        feats.append(torch.randn(n, 32, generator=g))
    return SparseTensor(torch.cat(feats), torch.cat(coords).int())


def _model():
    m = build("shape_flow", preset="tiny", cond_channels=16, num_blocks=4)
    with torch.no_grad():  # make every block matter (the official init zeroes the head and adaLN)
        for p in m.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    return m.train()


def _step(m, k, x, cond, t):
    m.checkpoint_blocks = k
    m.zero_grad(set_to_none=True)
    meter = SavedTensorMeter(exclude=tuple(m.parameters()))
    with meter.track():
        out = m(x, t, cond).feats
    (out ** 2).mean().backward()
    assert m.last_checkpoint_blocks == k
    return out.detach(), {n: p.grad.clone() for n, p in m.named_parameters()}, meter.bytes


def test_same_outputs_and_gradients_and_less_memory_with_checkpointing():
    m = _model()
    x, cond, t = _batch([90, 150]), torch.randn(2, 5, 16), torch.tensor([250.0, 700.0])
    ref_out, ref_grad, _ = _step(m, 0, x, cond, t)
    saved = []
    for k in range(m.num_blocks + 1):
        out, grad, nbytes = _step(m, k, x, cond, t)
        saved.append(nbytes)
        assert torch.equal(out, ref_out), k
        for n in ref_grad:
            assert torch.allclose(grad[n], ref_grad[n], rtol=0, atol=1e-7), (k, n)
    print("saved activation bytes by checkpointed blocks k=0..4:", saved)
    assert all(a > b for a, b in zip(saved, saved[1:])), saved


def test_no_checkpointing_in_eval_or_no_grad():
    m = _model()
    m.checkpoint_blocks = m.num_blocks
    x, cond, t = _batch([20]), torch.randn(1, 5, 16), torch.tensor([100.0])
    with torch.no_grad():
        m(x, t, cond)
    assert m.last_checkpoint_blocks == 0
    with pytest.raises(ValueError, match="checkpoint_blocks"):
        m.checkpoint_blocks = 5


def test_ratio_block_mapping():
    assert [checkpoint_blocks_for_ratio(r, 30) for r in (1.0, 0.99, 0.5, 0.0)] == [0, 2, 16, 30]
    for k in range(2, 31):  # k = 1 has ratio 1.0 like k = 0 (official convention): never chosen
        assert checkpoint_blocks_for_ratio(ratio_of_checkpoint_blocks(k, 30), 30) in (k, k + 1)
    assert ratio_of_checkpoint_blocks(0, 30) == 1.0


def test_controller_explores_then_fits_the_linear_model():
    budget = 1000.0
    ctrl = LinearMemoryController(budget, target_ratio=0.75, max_ratio_start=0.5, refit_every=50, seed=0)
    first = [ctrl.ratio(100) for _ in range(200)]
    assert 0.0 <= min(first) and max(first) <= 0.5 and len(set(first)) > 100  # uniform exploration
    a, b = 2.0, 50.0  # true memory: peak = a·(tokens·ratio) + b
    g = torch.Generator().manual_seed(1)
    for _ in range(50):
        n = int(torch.randint(50, 400, (1,), generator=g))
        k = ctrl.checkpoint_blocks(n, 30)
        r = ratio_of_checkpoint_blocks(k, 30)
        ctrl.observe(n, r, a * n * r + b)
    assert ctrl.slope == pytest.approx(a) and ctrl.intercept == pytest.approx(b)
    assert ctrl.max_ratio == pytest.approx(0.6)
    # the chosen ratio keeps the modelled peak at target_ratio·budget, within the cap
    n = 600
    assert ctrl.ratio(n) == pytest.approx((0.75 * budget - b) / a / n)
    assert ctrl.ratio(10) == pytest.approx(0.6)


def test_model_uses_an_attached_controller():
    m = _model()
    ctrl = LinearMemoryController(1e9, max_ratio_start=0.0)  # ratio 0 before a fit: checkpoint everything
    m.memory_controller = ctrl
    x, cond, t = _batch([30, 12]), torch.randn(2, 5, 16), torch.tensor([250.0, 700.0])
    with LinearMemoryController.measure("cpu") as peak:
        m(x, t, cond).feats.sum().backward()
    assert m.last_checkpoint_blocks == m.num_blocks and m.last_num_tokens == 42
    ctrl.observe(m.last_num_tokens, m.last_memory_ratio, peak["peak_bytes"])
    assert peak["peak_bytes"] > 0 and ctrl.steps == 1


def test_bf16_autocast_step_with_checkpointing_matches_without():
    m = _model()
    x, cond, t = _batch([40, 25]), torch.randn(2, 5, 16), torch.tensor([250.0, 700.0])
    grads = []
    for k in (0, m.num_blocks):
        m.checkpoint_blocks = k
        m.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = m(x, t, cond).feats
        assert out.dtype == torch.bfloat16
        out.float().square().mean().backward()
        grads.append({n: p.grad.clone() for n, p in m.named_parameters()})
    for n, g in grads[0].items():
        assert torch.isfinite(g).all() and torch.equal(g, grads[1][n]), n
