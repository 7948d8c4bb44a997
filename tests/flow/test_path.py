from __future__ import annotations

import pytest
import torch

from trellis2.flow import (
    SIGMA_MIN,
    diffuse,
    noise_from_velocity,
    shift_time,
    velocity_from_x0,
    velocity_target,
    x0_from_velocity,
)
from trellis2.sparse import SparseTensor


def _pair(shape=(4, 3, 5), seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g, dtype=dtype) * 2 + 1, torch.randn(shape, generator=g, dtype=dtype)


def test_diffuse_end_points_are_noise_and_data_plus_sigma_noise():
    x0, eps = _pair()
    assert torch.equal(diffuse(x0, 1.0, eps), eps)
    assert torch.allclose(diffuse(x0, 0.0, eps), x0 + SIGMA_MIN * eps, atol=0, rtol=1e-15)


def test_velocity_target_is_the_time_derivative_of_the_path():
    x0, eps = _pair()
    for t in (0.1, 0.5, 0.93):
        h = 1e-6
        fd = (diffuse(x0, t + h, eps) - diffuse(x0, t - h, eps)) / (2 * h)
        assert torch.allclose(fd, velocity_target(x0, eps), atol=1e-8)


def test_recovery_formulas_invert_the_path():
    x0, eps = _pair(dtype=torch.float32)
    v = velocity_target(x0, eps)
    for t in (0.0, 0.3, 1.0):
        xt = diffuse(x0, t, eps)
        assert torch.allclose(x0_from_velocity(xt, t, v), x0, atol=1e-5)
        assert torch.allclose(noise_from_velocity(xt, t, v), eps, atol=1e-5)
        if t > 0:  # at t = 0 the inverse divides by sigma_min: ill-conditioned in fp32
            assert torch.allclose(velocity_from_x0(xt, t, x0), v, atol=1e-4)


def test_per_sample_times_on_dense_and_sparse_states():
    x0, eps = _pair((3, 2, 4))
    t = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    xt = diffuse(x0, t, eps)
    for b in range(3):
        assert torch.allclose(xt[b], diffuse(x0[b], float(t[b]), eps[b]))
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [2, 0, 1, 0], [2, 0, 0, 1]], dtype=torch.int32)
    f0, fe = _pair((5, 3))
    sx0, seps = SparseTensor(f0, coords), SparseTensor(fe, coords)
    sxt = diffuse(sx0, t, seps)
    rows_t = t[coords[:, 0].long()].unsqueeze(1)
    assert torch.allclose(sxt.feats, (1 - rows_t) * f0 + (SIGMA_MIN + (1 - SIGMA_MIN) * rows_t) * fe)
    assert torch.allclose(x0_from_velocity(sxt, t, velocity_target(sx0, seps)).feats, f0, atol=1e-10)
    with pytest.raises(ValueError, match="per-sample values"):
        diffuse(x0, torch.rand(5), eps)


def test_shift_is_monotone_with_fixed_end_points():
    t = torch.linspace(0, 1, 101, dtype=torch.float64)
    for r in (0.5, 3.0, 5.0):
        s = shift_time(t, r)
        assert s[0] == 0 and s[-1] == 1 and bool((s.diff() > 0).all())
    assert shift_time(0.5, 3.0) == pytest.approx(0.75)
    assert torch.equal(shift_time(t, 1.0), t)
    with pytest.raises(ValueError, match="> 0"):
        shift_time(t, 0.0)
