"""trellis2.flow — the flow-matching core (plain torch): the rectified-flow path, training timestep
samplers (``TIMESTEP_SAMPLERS``: ``uniform``, ``logit_normal``), CFG condition dropout, ODE samplers
with guidance (``FLOW_SAMPLERS``: ``euler``, ``heun``), the per-timestep-bin loss helper and the per-channel
latent normalisation.

Conventions are the official TRELLIS.2 ones: t = 0 is data, t = 1 is noise, ``σ = sigma_min = 1e-5``,
models are called ``model(x_t, 1000·t, cond, **kwargs)`` and predict the velocity ``(1 − σ)·ε − x0``.
See ``docs/training.md`` (flow matching).
"""

from trellis2.flow.bins import DEFAULT_NUM_BINS, BinAccumulator, timestep_bin_sums, timestep_bins
from trellis2.flow.cfg import DEFAULT_P_UNCOND, NullCondition, batch_cat, cfg_dropout, null_condition_like
from trellis2.flow.normalization import LatentNormalization
from trellis2.flow.path import (
    SIGMA_MIN,
    TIME_SCALE,
    diffuse,
    model_time,
    noise_from_velocity,
    shift_time,
    velocity_from_x0,
    velocity_target,
    x0_from_velocity,
)
from trellis2.flow.samplers import (DEFAULT_MULTI_MODE, MULTI_MODES, EulerSampler, FlowSampler, HeunSampler,
                                    SampleOutput, build_flow_sampler, time_grid)
from trellis2.flow.state import DENSE_OPS, SPARSE_OPS, DenseOps, SparseOps, StateOps, ops_for
from trellis2.flow.timesteps import LogitNormalTimesteps, TimestepSampler, UniformTimesteps, build_timestep_sampler

__all__ = [
    "SIGMA_MIN", "TIME_SCALE", "diffuse", "velocity_target", "x0_from_velocity", "noise_from_velocity",
    "velocity_from_x0", "shift_time", "model_time",
    "StateOps", "DenseOps", "SparseOps", "DENSE_OPS", "SPARSE_OPS", "ops_for",
    "TimestepSampler", "UniformTimesteps", "LogitNormalTimesteps", "build_timestep_sampler",
    "DEFAULT_P_UNCOND", "NullCondition", "null_condition_like", "cfg_dropout", "batch_cat",
    "FlowSampler", "EulerSampler", "HeunSampler", "SampleOutput", "time_grid", "build_flow_sampler", "MULTI_MODES",
    "DEFAULT_MULTI_MODE",
    "DEFAULT_NUM_BINS", "timestep_bin_sums", "timestep_bins", "BinAccumulator",
    "LatentNormalization",
]
