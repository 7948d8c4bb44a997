from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from trellis2.flow import (
    SIGMA_MIN,
    EulerSampler,
    HeunSampler,
    SPARSE_OPS,
    build_flow_sampler,
    diffuse,
    time_grid,
    velocity_target,
    x0_from_velocity,
)
from trellis2.registry import FLOW_SAMPLERS
from trellis2.sparse import SparseTensor

MU, S = 2.0, 0.5  # the Gaussian target N(MU, S²)


def gaussian_velocity(mu: float, s: float, sigma: float = SIGMA_MIN):
    """The exact E[v | x_t] of the path for data x0 ~ N(mu, s²): x_t is Gaussian with mean (1 − t)·mu and
    variance (1 − t)²s² + a², a = σ + (1 − σ)t; Cov(v, x_t) = (1 − σ)a − (1 − t)s², E[v] = −mu."""

    def model_fn(x, t_scaled, cond, **kw):
        t = float(t_scaled[0]) / 1000.0
        a = sigma + (1 - sigma) * t
        var = (1 - t) ** 2 * s * s + a * a
        cov = (1 - sigma) * a - (1 - t) * s * s
        return -mu + cov / var * (x - (1 - t) * mu)

    return model_fn


def _affine_result(sampler, steps: int, mu: float = MU, s: float = S, **kw) -> tuple[float, float]:
    """The sampler's map on an affine field is affine: mean and std of its image of N(0, 1), exactly."""
    out = sampler.sample(gaussian_velocity(mu, s), torch.tensor([0.0, 1.0], dtype=torch.float64), steps=steps,
                         **kw).samples
    return float(out[0]), float(out[1] - out[0])


def _w2_error(sampler, steps: int) -> float:
    mean, std = _affine_result(sampler, steps)
    return float(np.hypot(mean - MU, std - np.sqrt(S * S + SIGMA_MIN**2)))


def _slope(sampler, steps=(16, 32, 64, 128, 256)) -> float:
    errs = [_w2_error(sampler, n) for n in steps]
    return float(np.polyfit(np.log(steps), np.log(errs), 1)[0])


def test_registry_and_builder():
    assert {"euler", "heun"} <= set(FLOW_SAMPLERS.names())
    s = build_flow_sampler("heun", sigma_min=1e-4)
    assert isinstance(s, HeunSampler) and s.sigma_min == 1e-4


def test_euler_and_heun_reproduce_a_gaussian_target():
    mu, s = 2.0, 1.0
    noise = torch.randn(100_000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    out = EulerSampler().sample(gaussian_velocity(mu, s), noise, steps=100).samples
    mean_err, std_err = out.mean().item() / mu - 1, out.std().item() / s - 1
    exact_mean, exact_std = _affine_result(EulerSampler(), 100, mu, s)
    heun_mean, heun_std = _affine_result(HeunSampler(), 100, mu, s)
    print(f"\nN({mu}, {s}²), euler 100 steps, 1e5 samples: mean {out.mean().item():.4f} ({mean_err:+.2%}), "
          f"std {out.std().item():.4f} ({std_err:+.2%}); exact map: mean {exact_mean:.6f}, std {exact_std:.6f} "
          f"({exact_std / s - 1:+.3%}); heun 100 steps: std {heun_std:.6f} ({heun_std / s - 1:+.4%})")
    assert abs(mean_err) < 0.01 and abs(exact_mean - mu) < 1e-9
    # first-order error: on this path Euler's std comes out ≥ 1.27/steps low (target stds 0.05 to 10)
    assert abs(std_err) < 0.015 and abs(exact_std / s - 1) < 0.015
    assert abs(heun_mean - mu) < 1e-9 and abs(heun_std / s - 1) < 1e-4


def test_euler_std_error_is_a_property_of_the_path_and_within_1_percent_from_128_steps():
    """Euler's std comes out at least 1.277/steps low for every Gaussian target and time shift tried (the
    least at target std 1 without shift): 1.28 % at 100 steps, within 1 % from 128 steps on."""
    worst_best = []
    for s in (0.1, 0.5, 1.0, 2.0, 10.0):
        for r in (0.5, 1.0, 3.0):
            _, std = _affine_result(EulerSampler(), 100, 1.0, s, rescale_t=r)
            worst_best.append(100 * (1 - std / np.hypot(s, SIGMA_MIN)))
    least = min(worst_best)
    at_128 = 1 - _affine_result(EulerSampler(), 128, 1.0, 1.0)[1]
    print(f"\neuler, 100 steps: std low by {least:.3f}/steps at the least (target std 1, no shift); "
          f"128 steps: {at_128:.3%}")
    assert 1.27 < least < 1.29
    assert 0 < at_128 < 0.01


def test_error_falls_linearly_for_euler_and_quadratically_for_heun():
    euler, heun = _slope(EulerSampler()), _slope(HeunSampler())
    print(f"\nlog-log slope of the W2 error vs steps (16..256): euler {euler:.3f}, heun {heun:.3f}")
    assert -1.1 < euler < -0.9
    assert -2.3 < heun < -1.8


@pytest.mark.parametrize("sampler_cls", [EulerSampler, HeunSampler])
def test_the_exact_constant_velocity_lands_on_x0_plus_sigma_noise(sampler_cls):
    g = torch.Generator().manual_seed(1)
    x0, eps = torch.randn(3, 4, generator=g, dtype=torch.float64), torch.randn(3, 4, generator=g, dtype=torch.float64)
    v = velocity_target(x0, eps)
    for steps, r in ((1, 1.0), (7, 3.0), (12, 5.0)):
        out = sampler_cls().sample(lambda x, t, c: v, eps, steps=steps, rescale_t=r, return_x0=True)
        assert torch.allclose(out.samples, x0 + SIGMA_MIN * eps, atol=1e-12)
        assert len(out.x0_predictions) == steps
        assert torch.allclose(out.x0_predictions[-1], x0, atol=1e-12)


def test_rescale_t_grid_equals_the_formula():
    for steps, r in ((12, 3.0), (12, 5.0), (50, 1.0), (7, 0.5)):
        base = np.linspace(1, 0, steps + 1)
        assert np.allclose(time_grid(steps, r), r * base / (1 + (r - 1) * base), atol=0, rtol=1e-15)
        grid = time_grid(steps, r)
        assert grid[0] == 1.0 and grid[-1] == 0.0 and all(a > b for a, b in zip(grid, grid[1:]))
    assert np.allclose(time_grid(12, 3.0)[:4], [1.0, 0.9706, 0.9375, 0.9], atol=1e-4)
    with pytest.raises(ValueError, match="positive integer"):
        time_grid(0)


class CondMLP(nn.Module):
    """A small velocity model of (x [B, D], t, cond [B, L, C]); rows of the batch are independent."""

    def __init__(self, dim=3, cond_dim=4):
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(dim + cond_dim + 1, 32), nn.SiLU(), nn.Linear(32, dim))

    def forward(self, x, t, cond):
        return self.net(torch.cat([x, cond.mean(dim=1), t.unsqueeze(1) / 1000], dim=1))


class Counter:
    def __init__(self, fn):
        self.fn, self.batch_sizes = fn, []

    def __call__(self, x, t, cond, **kw):
        self.batch_sizes.append(x.shape[0] if isinstance(x, torch.Tensor) else x.batch_size)
        return self.fn(x, t, cond, **kw)


def _inputs(b=5, seed=2):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, generator=g), torch.randn(b, 2, 4, generator=g), torch.zeros(b, 2, 4)


def test_strength_one_equals_no_guidance_bit_for_bit_with_one_pass_per_step():
    model = CondMLP()
    noise, cond, neg = _inputs()
    plain = Counter(model)
    ref = EulerSampler().sample(plain, noise, cond, steps=10).samples
    guided = Counter(model)
    out = EulerSampler().sample(guided, noise, cond, neg, steps=10, guidance_strength=1.0, guidance_rescale=0.7)
    assert torch.equal(out.samples, ref)
    assert guided.batch_sizes == [5] * 10 and out.model_calls == 10


def test_batched_cfg_equals_two_serial_passes():
    # fp64, so that matmul kernels picked per batch size do not blur the comparison
    model = CondMLP().double()
    noise, cond, neg = (x.double() for x in _inputs())
    for sampler in (EulerSampler(), HeunSampler()):
        kw = dict(steps=12, guidance_strength=7.5, guidance_rescale=0.7, guidance_interval=(0.6, 1.0), rescale_t=5.0)
        batched = sampler.sample(model, noise, cond, neg, batched_cfg=True, **kw).samples
        serial = sampler.sample(model, noise, cond, neg, batched_cfg=False, **kw).samples
        assert (batched - serial).abs().max().item() < 1e-6
        unguided = sampler.sample(model, noise, cond, steps=12, rescale_t=5.0).samples
        assert (batched - unguided).abs().max().item() > 1e-2  # guidance did something


def test_model_calls_inside_and_outside_the_guidance_interval():
    model = CondMLP()
    noise, cond, neg = _inputs(b=2)
    kw = dict(steps=12, guidance_strength=7.5, guidance_interval=(0.6, 1.0), rescale_t=5.0)
    grid = time_grid(12, 5.0)
    inside = [0.6 <= t <= 1.0 for t in grid[:-1]]
    assert sum(inside) == 10  # the official SS setting: 10 of 12 steps guided
    batched = Counter(model)
    EulerSampler().sample(batched, noise, cond, neg, **kw)
    assert batched.batch_sizes == [4 if g else 2 for g in inside]
    serial = Counter(model)
    out = EulerSampler().sample(serial, noise, cond, neg, batched_cfg=False, **kw)
    assert len(serial.batch_sizes) == out.model_calls == 10 * 2 + 2
    heun = Counter(model)
    HeunSampler().sample(heun, noise, cond, neg, **kw)
    evaluated = [t for pair in zip(grid[:-1], grid[1:]) for t in pair]  # Heun evaluates at t and t_prev
    assert heun.batch_sizes == [4 if 0.6 <= t <= 1.0 else 2 for t in evaluated]
    texture = Counter(model)  # the texture stage: w = 1 makes every step one conditional pass
    EulerSampler().sample(texture, noise, cond, neg, steps=12, guidance_strength=1.0, guidance_interval=(0.6, 0.9))
    assert texture.batch_sizes == [2] * 12
    uncond = Counter(lambda x, t, c: model(x, t, c) if c is neg else pytest.fail("conditional pass at w = 0"))
    EulerSampler().sample(uncond, noise, cond, neg, steps=3, guidance_strength=0.0)
    assert uncond.batch_sizes == [2] * 3


def test_guidance_rescale_zero_is_plain_cfg_and_one_restores_the_conditional_std():
    model = CondMLP()
    noise, cond, neg = _inputs()
    w = 4.0
    t_in = torch.full((5,), 1000.0)
    v_c, v_u = model(noise, t_in, cond), model(noise, t_in, neg)
    x0_c = x0_from_velocity(noise, 1.0, v_c)
    for phi in (0.0, 1.0, 0.5):
        out = EulerSampler().sample(model, noise, cond, neg, steps=1, guidance_strength=w, guidance_rescale=phi,
                                    return_x0=True)
        x0 = out.x0_predictions[0]
        x0_cfg = x0_from_velocity(noise, 1.0, w * v_c + (1 - w) * v_u)
        if phi == 0.0:
            assert torch.allclose(out.samples, noise - (w * v_c + (1 - w) * v_u), atol=1e-6)
        if phi == 1.0:
            assert torch.allclose(x0.std(dim=1), x0_c.std(dim=1), rtol=1e-4)
        if phi == 0.5:
            expect = 0.5 * x0_cfg * (x0_c.std(dim=1) / x0_cfg.std(dim=1)).unsqueeze(1) + 0.5 * x0_cfg
            assert torch.allclose(x0, expect, atol=1e-5)


def test_guidance_needs_a_negative_condition_and_checks_parameters():
    model = CondMLP()
    noise, cond, _ = _inputs()
    with pytest.raises(ValueError, match="neg_cond"):
        EulerSampler().sample(model, noise, cond, steps=4, guidance_strength=3.0)
    EulerSampler().sample(model, noise, cond, steps=4, guidance_strength=3.0, guidance_interval=(2.0, 3.0))
    with pytest.raises(ValueError, match="lo <= hi"):
        EulerSampler().sample(model, noise, cond, steps=4, guidance_interval=(0.9, 0.6))
    with pytest.raises(ValueError, match="guidance_rescale"):
        EulerSampler().sample(model, noise, cond, steps=4, guidance_rescale=2.0)


class SparseModel(nn.Module):
    """A sparse velocity model: per-voxel MLP plus the per-sample mean of the features (so a sample
    leaking into another in the batched pass would show), conditioned on [B, L, C] tokens."""

    def __init__(self, dim=3, cond_dim=4):
        super().__init__()
        torch.manual_seed(3)
        self.net = nn.Sequential(nn.Linear(2 * dim + cond_dim + 1, 32), nn.SiLU(), nn.Linear(32, dim))

    def forward(self, x: SparseTensor, t, cond, bias=None):
        idx = x.batch_index
        per_sample = torch.cat([x.mean(), cond.mean(dim=1), t.unsqueeze(1) / 1000], dim=1)
        out = self.net(torch.cat([x.feats, per_sample[idx]], dim=1))
        if bias is not None:
            out = out + bias.feats
        return x.replace(out)


def _sparse_batch(dtype=torch.float32):
    counts = [4, 1, 6]
    coords = torch.cat([torch.tensor([[b, i, 0, 0] for i in range(n)], dtype=torch.int32) for b, n in enumerate(counts)])
    g = torch.Generator().manual_seed(4)
    noise = SparseTensor(torch.randn(len(coords), 3, generator=g, dtype=dtype), coords)
    cond = torch.randn(3, 2, 4, generator=g, dtype=dtype)
    return noise, cond, torch.zeros_like(cond)


def test_sparse_states_sample_batched_as_serial_and_per_sample_as_alone():
    model = SparseModel().double()
    noise, cond, neg = _sparse_batch(torch.float64)
    bias = noise.replace(torch.linspace(-1, 1, noise.num_voxels * 3, dtype=torch.float64).reshape(-1, 3))
    kw = dict(steps=6, guidance_strength=3.0, guidance_rescale=0.5, guidance_interval=(0.5, 1.0), rescale_t=3.0,
              model_kwargs={"bias": bias})
    batched = Counter(model)
    a = EulerSampler().sample(batched, noise, cond, neg, **kw).samples
    b = EulerSampler().sample(model, noise, cond, neg, batched_cfg=False, **kw).samples
    assert isinstance(a, SparseTensor) and a.structure is noise.structure
    assert (a.feats - b.feats).abs().max().item() < 1e-6
    assert 6 in batched.batch_sizes and 3 in batched.batch_sizes
    for i in range(3):  # sample i alone gives the same trajectory
        one = EulerSampler().sample(model, noise.select([i]), cond[i : i + 1], neg[i : i + 1],
                                    **{**kw, "model_kwargs": {"bias": bias.select([i])}}).samples
        assert torch.allclose(one.feats, a.feats[noise.layout[i]], atol=1e-6)


def test_sparse_rescale_std_is_the_per_sample_population_std():
    noise, _, _ = _sparse_batch()
    std = SPARSE_OPS.per_sample_std(noise)
    for i, sl in enumerate(noise.layout):
        assert std[i].item() == pytest.approx(noise.feats[sl].std(unbiased=False).item(), rel=1e-5)


def test_sparse_path_and_oracle():
    noise, _, _ = _sparse_batch()
    x0 = noise.replace(noise.feats * 0.3 + 1.0)
    eps = noise
    v = velocity_target(x0, eps)
    out = HeunSampler().sample(lambda x, t, c: v, diffuse(x0, 1.0, eps), steps=5, rescale_t=3.0).samples
    assert torch.allclose(out.feats, x0.feats + SIGMA_MIN * eps.feats, atol=1e-5)


def test_progress_bar_runs(capsys):
    model = CondMLP()
    noise, cond, neg = _inputs()
    out = EulerSampler().sample(model, noise, cond, neg, steps=3, guidance_strength=2.0, progress=True)
    assert out.samples.shape == noise.shape and out.timesteps == time_grid(3)


def test_sparse_doubling_is_built_once_per_structure():
    noise, _, _ = _sparse_batch()
    a, b = SPARSE_OPS.duplicate(noise), SPARSE_OPS.duplicate(noise * 2.0)
    assert a.structure is b.structure and a.batch_size == 6
    assert torch.equal(a.coords[:, 0], torch.cat([noise.coords[:, 0], noise.coords[:, 0] + 3]))
    first, second = SPARSE_OPS.halves(b, noise)
    assert first.structure is noise.structure and torch.equal(second.feats, noise.feats * 2.0)
