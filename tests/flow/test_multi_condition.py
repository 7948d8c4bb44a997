"""Several conditions for the same samples (multi-image sampling): ``stochastic`` conditions step k on
condition k mod N, restarting at every call; ``multidiffusion`` guides with the mean of the per-condition
velocities from one N-fold forward. Copies of one condition give the single-condition result."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch import nn

from trellis2.flow import MULTI_MODES, SPARSE_OPS, EulerSampler, HeunSampler, time_grid, x0_from_velocity
from trellis2.sparse import SparseTensor

GUIDED = dict(guidance_strength=3.0, guidance_rescale=0.7, guidance_interval=(0.4, 1.0), rescale_t=3.0)


class CondNet(nn.Module):
    """A velocity model of (x [B, D], t, cond [B, L, C]) that depends non-linearly on the condition (so a mean of
    velocities differs from the velocity of a mean condition); rows of the batch are independent."""

    def __init__(self, dim=3, cond_dim=4):
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(dim + cond_dim + 1, 32), nn.Tanh(), nn.Linear(32, dim))

    def forward(self, x, t, cond):
        return self.net(torch.cat([x, cond.mean(dim=1), t.unsqueeze(1) / 1000], dim=1))


class Recorder:
    """Calls the model, recording each call's batch size and which of ``conds`` (or ``"neg"``) every sample
    of the call was conditioned on."""

    def __init__(self, fn, conds, neg):
        self.fn, self.conds, self.neg, self.calls = fn, conds, neg, []

    def _which(self, row: torch.Tensor):
        if torch.equal(row, self.neg[0]):
            return "neg"
        return next(i for i, c in enumerate(self.conds) if torch.equal(row, c[0]))

    def __call__(self, x, t, cond, **kw):
        self.calls.append([self._which(row) for row in cond])
        return self.fn(x, t, cond, **kw)


def _inputs(n_conds=3, b=1, seed=2, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(b, 3, generator=g, dtype=dtype)
    conds = [torch.randn(1, 2, 4, generator=g, dtype=dtype).expand(b, 2, 4).contiguous() for _ in range(n_conds)]
    return noise, conds, torch.zeros(b, 2, 4, dtype=dtype)


def test_stochastic_takes_one_condition_per_step_in_turn_with_the_usual_guidance():
    model = CondNet().double()
    noise, conds, neg = _inputs(3)
    steps = 7
    rec = Recorder(model, conds, neg)
    out = EulerSampler().sample(rec, noise, conds, neg, steps=steps, batched_cfg=False, **GUIDED)
    guided = [0.4 <= t <= 1.0 for t in time_grid(steps, 3.0)[:-1]]
    expected = []
    for k, g in enumerate(guided):
        expected += [[k % 3], ["neg"]] if g else [[k % 3]]
    assert rec.calls == expected
    conditional = [c for c in rec.calls if c != ["neg"]]
    assert len(conditional) == steps and out.model_calls == steps + sum(guided)
    # each step is the usual guided step on its condition: the single-condition run of a model that swaps in
    # the step's condition (found from t) gives the same trajectory
    grid = time_grid(steps, 3.0)

    def swapped(x, t, cond):
        k = min(range(steps), key=lambda i: abs(1000 * grid[i] - float(t[0])))
        return model(x, t, cond if cond is neg else conds[k % 3])

    ref = EulerSampler().sample(swapped, noise, conds[0], neg, steps=steps, batched_cfg=False, **GUIDED).samples
    assert torch.equal(out.samples, ref)


def test_stochastic_heun_keeps_the_step_condition_for_both_evaluations():
    model = CondNet().double()
    noise, conds, neg = _inputs(2)
    rec = Recorder(model, conds, neg)
    HeunSampler().sample(rec, noise, conds, neg, steps=3, guidance_strength=1.0)
    assert rec.calls == [[0], [0], [1], [1], [0], [0]]


def test_stochastic_counter_restarts_at_every_call():
    model = CondNet().double()
    noise, conds, neg = _inputs(2)
    sampler = EulerSampler()
    rec = Recorder(model, conds, neg)
    first = sampler.sample(rec, noise, conds, neg, steps=3).samples
    second = sampler.sample(rec, noise, conds, neg, steps=3).samples
    assert rec.calls == [[0], [1], [0]] * 2  # a counter kept across calls would give [1], [0], [1] the second time
    assert torch.equal(first, second)


def test_stochastic_warns_when_some_conditions_get_no_step(caplog):
    model = CondNet().double()
    noise, conds, neg = _inputs(3)
    rec = Recorder(model, conds, neg)
    with caplog.at_level("WARNING", logger="trellis2.flow.samplers"):
        EulerSampler().sample(rec, noise, conds, neg, steps=2)
    assert rec.calls == [[0], [1]] and "3 conditions over 2 steps" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="trellis2.flow.samplers"):
        EulerSampler().sample(model, noise, conds, neg, steps=3)
        EulerSampler().sample(model, noise, conds, neg, steps=2, multi_mode="multidiffusion")
    assert caplog.text == ""


def test_multidiffusion_is_one_n_fold_conditional_call_plus_one_unconditional_per_guided_step():
    model = CondNet().double()
    b = 2
    noise, conds, neg = _inputs(3, b=b)
    steps = 6
    guided = [0.4 <= t <= 1.0 for t in time_grid(steps, 3.0)[:-1]]
    for batched in (True, False):
        rec = Recorder(model, conds, neg)
        out = EulerSampler().sample(rec, noise, conds, neg, steps=steps, multi_mode="multidiffusion",
                                    batched_cfg=batched, **GUIDED)
        views = [0] * b + [1] * b + [2] * b
        expected = []
        for g in guided:
            expected += [views, ["neg"] * b] if g else [views]
        assert rec.calls == expected and out.model_calls == steps + sum(guided)
    rec = Recorder(model, conds, neg)  # strength 1 (the material flow's default): no unconditional pass at all
    EulerSampler().sample(rec, noise, conds, neg, steps=steps, multi_mode="multidiffusion", guidance_strength=1.0)
    assert rec.calls == [views] * steps


def test_multidiffusion_guides_with_the_mean_of_the_conditional_velocities():
    model = CondNet().double()
    noise, conds, neg = _inputs(3, b=2)
    t_in = torch.full((2,), 1000.0, dtype=torch.float64)
    v_mean = sum(model(noise, t_in, c) for c in conds) / 3
    v_u = model(noise, t_in, neg)
    w, phi = 3.0, 0.7
    out = EulerSampler().sample(model, noise, conds, neg, steps=1, multi_mode="multidiffusion", guidance_strength=w,
                                guidance_rescale=phi, return_x0=True)
    x0_c = x0_from_velocity(noise, 1.0, v_mean)
    x0_cfg = x0_from_velocity(noise, 1.0, w * v_mean + (1 - w) * v_u)
    ratio = (x0_c.std(dim=1) / x0_cfg.std(dim=1)).unsqueeze(1)
    assert torch.allclose(out.x0_predictions[0], phi * ratio * x0_cfg + (1 - phi) * x0_cfg, atol=1e-12)
    # not the velocity of the mean condition: the mean is over velocities
    mean_cond = EulerSampler().sample(model, noise, sum(conds) / 3, neg, steps=1, guidance_strength=w,
                                      guidance_rescale=phi).samples
    assert (mean_cond - out.samples).abs().max() > 1e-4


def test_multidiffusion_does_not_depend_on_the_order_of_the_conditions():
    model = CondNet()
    noise, conds, neg = _inputs(3, b=2, dtype=torch.float32)
    outs = [EulerSampler().sample(model, noise, list(p), neg, steps=8, multi_mode="multidiffusion", **GUIDED).samples
            for p in itertools.permutations(conds)]
    spread = max((o - outs[0]).abs().max().item() for o in outs)
    print(f"\nmultidiffusion over the 6 orders of 3 conditions: largest difference {spread:.2e}")
    assert spread < 1e-5
    stochastic = [EulerSampler().sample(model, noise, list(p), neg, steps=8, **GUIDED).samples
                  for p in itertools.permutations(conds)]
    assert max((o - stochastic[0]).abs().max().item() for o in stochastic) > 1e-3  # the order matters there


class RowwiseNet(nn.Module):
    """An elementwise velocity model: each sample's output is the same whatever the batch around it (matrix
    products are not: CPU kernels picked per batch size round differently)."""

    def forward(self, x, t, cond):
        return torch.tanh(x * cond.mean(dim=(1, 2)).unsqueeze(1) + t.unsqueeze(1) / 1000) - 0.3 * x


@pytest.mark.parametrize("mode", MULTI_MODES)
@pytest.mark.parametrize("sampler_cls", [EulerSampler, HeunSampler])
def test_copies_of_one_condition_give_the_single_condition_result(mode, sampler_cls):
    noise, conds, neg = _inputs(1, b=2, dtype=torch.float32)
    for model in (RowwiseNet(), CondNet()):
        single = sampler_cls().sample(model, noise, conds[0], neg, steps=6, **GUIDED).samples
        one = sampler_cls().sample(model, noise, conds, neg, steps=6, multi_mode=mode, **GUIDED).samples
        assert torch.equal(one, single)  # a list of one is that condition
        two = sampler_cls().sample(model, noise, conds * 2, neg, steps=6, multi_mode=mode, **GUIDED).samples
        three = sampler_cls().sample(model, noise, conds * 3, neg, steps=6, multi_mode=mode, **GUIDED).samples
        if mode == "stochastic" or isinstance(model, RowwiseNet):
            assert torch.equal(two, single)  # the same passes; multidiffusion: (v + v) · 0.5 = v exactly
        assert torch.allclose(two, single, atol=1e-6) and torch.allclose(three, single, atol=1e-6)


class SparseModel(nn.Module):
    """A sparse velocity model with a per-sample feature mean (a sample leaking into another of the n-fold
    batch would show) and a sparse extra input."""

    def __init__(self, dim=3, cond_dim=4):
        super().__init__()
        torch.manual_seed(3)
        self.net = nn.Sequential(nn.Linear(2 * dim + cond_dim + 1, 16), nn.Tanh(), nn.Linear(16, dim))

    def forward(self, x: SparseTensor, t, cond, concat_cond=None):
        per_sample = torch.cat([x.mean(), cond.mean(dim=1), t.unsqueeze(1) / 1000], dim=1)
        return x.replace(self.net(torch.cat([x.feats, per_sample[x.batch_index]], dim=1)) + concat_cond.feats)


def test_sparse_multidiffusion_repeats_the_state_and_the_extra_inputs():
    counts = [3, 5]
    coords = torch.cat([torch.tensor([[b, i, 1, 0] for i in range(n)], dtype=torch.int32) for b, n in enumerate(counts)])
    g = torch.Generator().manual_seed(5)
    noise = SparseTensor(torch.randn(len(coords), 3, generator=g, dtype=torch.float64), coords)
    extra = noise.replace(torch.randn(len(coords), 3, generator=g, dtype=torch.float64))
    conds = [torch.randn(2, 2, 4, generator=g, dtype=torch.float64) for _ in range(3)]
    model = SparseModel().double()
    out = EulerSampler().sample(model, noise, conds, torch.zeros_like(conds[0]), steps=1, multi_mode="multidiffusion",
                                guidance_strength=1.0, model_kwargs={"concat_cond": extra}).samples
    t_in = torch.full((2,), 1000.0, dtype=torch.float64)
    v = sum(model(noise, t_in, c, concat_cond=extra).feats for c in conds) / 3
    assert out.structure is noise.structure
    assert torch.allclose(out.feats, noise.feats - v, atol=1e-12)
    tripled = SPARSE_OPS.repeat(noise, 3)
    assert tripled.batch_size == 6 and SPARSE_OPS.repeat(noise * 2.0, 3).structure is tripled.structure
    parts = SPARSE_OPS.chunks(tripled, noise, 3)
    assert all(p.structure is noise.structure and torch.equal(p.feats, noise.feats) for p in parts)


def test_bad_multi_condition_inputs_are_clear_errors():
    model = CondNet().double()
    noise, conds, neg = _inputs(2)
    with pytest.raises(ValueError, match="multi_mode"):
        EulerSampler().sample(model, noise, conds, neg, steps=2, multi_mode="average")
    with pytest.raises(ValueError, match="empty list"):
        EulerSampler().sample(model, noise, [], neg, steps=2)
    with pytest.raises(ValueError, match="one shape"):
        EulerSampler().sample(model, noise, [conds[0], conds[1][:, :1]], neg, steps=2, multi_mode="multidiffusion")
