from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from trellis2.flow import LogitNormalTimesteps, UniformTimesteps, build_timestep_sampler
from trellis2.registry import TIMESTEP_SAMPLERS, UnknownPluginError


def _draw(sampler, n=100_000, seed=0):
    return sampler(n, generator=torch.Generator().manual_seed(seed)).double().numpy()


def _logit_normal_cdf(mean, std, shift=1.0):
    def cdf(t):
        t = np.clip(np.asarray(t, dtype=np.float64), 1e-300, 1 - 1e-16)
        u = t / (shift - (shift - 1) * t)  # inverse of the shift t' = r t / (1 + (r - 1) t)
        return stats.norm.cdf((np.log(u) - np.log1p(-u) - mean) / std)

    return cdf


def test_registry_holds_the_samplers_and_build_checks_arguments():
    assert {"uniform", "logit_normal"} <= set(TIMESTEP_SAMPLERS.names())
    s = build_timestep_sampler({"name": "logit_normal", "mean": 1.0, "std": 1.0})
    assert isinstance(s, LogitNormalTimesteps) and (s.mean, s.std, s.shift) == (1.0, 1.0, 1.0)
    assert isinstance(build_timestep_sampler("uniform"), UniformTimesteps)
    with pytest.raises(UnknownPluginError, match="logit_normal"):
        build_timestep_sampler("lognormal")
    with pytest.raises(TypeError, match="logit_normal"):
        build_timestep_sampler({"name": "logit_normal", "mu": 1.0})


def test_logit_normal_passes_a_ks_test_and_the_wrong_parameters_fail_it():
    t = _draw(LogitNormalTimesteps(1.0, 1.0))
    assert stats.kstest(t, _logit_normal_cdf(1.0, 1.0)).pvalue > 1e-3
    assert stats.kstest(t, _logit_normal_cdf(0.0, 1.0)).pvalue < 1e-6
    shifted = _draw(LogitNormalTimesteps(0.0, 1.0, shift=3.0), seed=1)
    assert stats.kstest(shifted, _logit_normal_cdf(0.0, 1.0, shift=3.0)).pvalue > 1e-3
    assert stats.kstest(shifted, _logit_normal_cdf(0.0, 1.0)).pvalue < 1e-6


def test_ss_logit_normal_moments_match_the_official_figures():
    t = _draw(LogitNormalTimesteps(1.0, 1.0), n=1_000_000, seed=2)
    assert np.median(t) == pytest.approx(0.7311, abs=2e-3)
    assert t.mean() == pytest.approx(0.697, abs=2e-3)
    assert (t > 0.5).mean() == pytest.approx(0.841, abs=2e-3)
    assert t.min() > 0 and t.max() < 1


def test_uniform_and_shifted_uniform_distributions():
    u = _draw(UniformTimesteps())
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    r = 3.0
    shifted = _draw(UniformTimesteps(shift=r), seed=3)
    assert stats.kstest(shifted, lambda t: np.asarray(t) / (r - (r - 1) * np.asarray(t))).pvalue > 1e-3
    assert stats.kstest(shifted, "uniform").pvalue < 1e-6


def test_draws_follow_the_generator_and_land_on_the_device():
    s = LogitNormalTimesteps(1.0, 1.0)
    a = s(16, generator=torch.Generator().manual_seed(5))
    b = s(16, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.dtype == torch.float32 and a.shape == (16,)
    with pytest.raises(ValueError, match="std"):
        LogitNormalTimesteps(0.0, 0.0)
    with pytest.raises(ValueError, match="shift"):
        UniformTimesteps(shift=-1.0)
