"""ODE samplers with classifier-free guidance (registry ``FLOW_SAMPLERS``): ``euler``, ``heun``.

Usage (the official ``{name, args: {sigma_min}, params: {...}}`` sampler spec maps onto this)::

    sampler = FLOW_SAMPLERS.get("euler")(sigma_min=1e-5)
    out = sampler.sample(model_fn, noise, cond, neg_cond, steps=12, guidance_strength=7.5,
                         guidance_rescale=0.7, guidance_interval=(0.6, 1.0), rescale_t=5.0)
    out.samples          # x at t = 0

``model_fn(x_t, t_scaled, cond, **model_kwargs)`` returns the velocity; ``t_scaled`` is the (B,) float32
tensor ``1000·t``. ``x`` is a dense (B, ...) tensor or a :class:`~trellis2.sparse.SparseTensor` (or any
state with a :class:`~trellis2.flow.state.StateOps` passed as ``ops``).

Semantics (as the official ``FlowEulerGuidanceIntervalSampler``):

* time grid ``t_i = linspace(1, 0, steps + 1)`` in float64, shifted by ``t' = r·t / (1 + (r − 1)·t)``
  with ``r = rescale_t``; Euler update ``x ← x − (t − t_prev)·v(x, t)``;
* guidance ``v = w·v_c + (1 − w)·v_u`` when ``lo ≤ t ≤ hi`` (``guidance_interval``, inclusive, compared
  on the float64 grid); elsewhere, and whenever ``w = 1``, only the conditional pass runs (``w = 0``:
  only the unconditional one);
* rescale φ (``guidance_rescale``): both predictions are turned into x0 predictions,
  ``x0 = φ·x0_cfg·std(x0_c)/std(x0_cfg) + (1 − φ)·x0_cfg`` with per-sample stds over all entries, and
  back into a velocity;
* guided steps run the two passes as one forward of 2B samples by default (``batched_cfg=True``: the
  state is duplicated with ``ops.duplicate``, ``cond``/``neg_cond`` and every tensor, SparseTensor or
  dict in ``model_kwargs`` are concatenated along the batch); ``batched_cfg=False`` runs them serially
  (less memory, and for models whose extra inputs cannot be batched).

``heun`` is the second-order variant: an Euler predictor to ``t_prev`` and the trapezoidal corrector
``x ← x − (t − t_prev)·(v(x, t) + v(x̃, t_prev)) / 2`` on every step (2 velocity evaluations per step).

Several conditions for the same samples (e.g. N views of one object): ``cond`` is a list of N conditions,
each for the whole batch, and ``multi_mode`` says how they are used (:data:`MULTI_MODES`):

* ``stochastic`` (the default): step ``k`` of this call conditions on ``cond[k mod N]`` (both evaluations of
  a Heun step), with the usual guidance on that condition: as many conditional passes as with one condition.
  The step counter belongs to the call, so every ``sample`` starts again from ``cond[0]``; with more
  conditions than steps the last ones are never used (a warning says so);
* ``multidiffusion``: the conditional velocity is the mean of the N per-condition velocities, computed as one
  forward of N·B samples (the state and every tensor input of ``model_kwargs`` repeated N times); the
  unconditional velocity, where guidance is active, is one forward of B samples of its own (the N-fold batch
  is already the large one); guidance, rescale and the guidance interval apply to the mean.

A list of one condition is the same as that condition alone.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from trellis2.flow.cfg import batch_cat
from trellis2.flow.path import SIGMA_MIN, model_time, shift_time, velocity_from_x0, x0_from_velocity
from trellis2.flow.state import SPARSE_OPS, StateOps, ops_for
from trellis2.registry import FLOW_SAMPLERS
from trellis2.sparse import SparseTensor

__all__ = ["FlowSampler", "EulerSampler", "HeunSampler", "SampleOutput", "time_grid", "build_flow_sampler",
           "MULTI_MODES", "DEFAULT_MULTI_MODE"]

log = logging.getLogger(__name__)

ModelFn = Callable[..., Any]

MULTI_MODES = ("stochastic", "multidiffusion")
"""How a list of conditions is used (see the module docstring)."""
DEFAULT_MULTI_MODE = "stochastic"


def time_grid(steps: int, rescale_t: float = 1.0) -> list[float]:
    """The ``steps + 1`` sampling times from 1 to 0 (float64, shifted by ``rescale_t``)."""
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps}")
    return [float(t) for t in shift_time(np.linspace(1.0, 0.0, int(steps) + 1), float(rescale_t))]


@dataclass
class SampleOutput:
    """``samples``: the state at t = 0; ``x0_predictions``: the x0 prediction of every step (with
    ``return_x0``); ``timesteps``: the grid; ``model_calls``: forwards of ``model_fn``."""

    samples: Any
    timesteps: list[float]
    model_calls: int
    x0_predictions: Optional[list[Any]] = None


@dataclass
class _Guidance:
    strength: float
    rescale: float
    interval: tuple[float, float]
    batched: bool

    def active(self, t: float) -> bool:
        return self.strength != 1.0 and self.interval[0] <= t <= self.interval[1]


@dataclass
class _Context:
    model_fn: ModelFn
    cond: Any
    neg_cond: Any
    kwargs: Mapping[str, Any]
    ops: StateOps
    guidance: _Guidance
    views: Optional[Any] = None  # multidiffusion: the N conditions concatenated along the batch
    num_views: int = 1
    calls: int = 0
    doubled_kwargs: Optional[dict[str, Any]] = field(default=None)
    repeated_kwargs: Optional[dict[str, Any]] = field(default=None)


def _duplicate_input(v: Any) -> Any:
    """A model input for the 2B-sample batched forward: tensors, SparseTensors and dicts are doubled."""
    if isinstance(v, SparseTensor):
        return SPARSE_OPS.duplicate(v)
    if isinstance(v, torch.Tensor):
        return torch.cat([v, v], 0)
    if isinstance(v, Mapping):
        return {k: _duplicate_input(x) for k, x in v.items()}
    return v


def _repeat_input(v: Any, n: int) -> Any:
    """A model input for the n·B-sample multidiffusion forward: tensors, SparseTensors and dicts repeated."""
    if isinstance(v, SparseTensor):
        return SPARSE_OPS.repeat(v, n)
    if isinstance(v, torch.Tensor):
        return torch.cat([v] * n, 0)
    if isinstance(v, Mapping):
        return {k: _repeat_input(x, n) for k, x in v.items()}
    return v


def _cat_conditions(conds: Sequence[Any]) -> Any:
    """N conditions (tensors or dicts of tensors, equal batch sizes) concatenated along the batch."""
    first = conds[0]
    if isinstance(first, torch.Tensor):
        if any(not isinstance(c, torch.Tensor) or c.shape != first.shape for c in conds):
            raise ValueError(f"multidiffusion needs conditions of one shape, got "
                             f"{[tuple(c.shape) if isinstance(c, torch.Tensor) else type(c).__name__ for c in conds]}")
        return torch.cat([c.to(first.dtype) for c in conds], 0)
    if isinstance(first, Mapping):
        if any(not isinstance(c, Mapping) or set(c) != set(first) for c in conds):
            raise ValueError("multidiffusion needs condition dicts with the same keys")
        return {k: _cat_conditions([c[k] for c in conds]) for k in first}
    raise TypeError(f"multidiffusion batches tensor or dict conditions, got {type(first).__name__}")


class FlowSampler:
    """Base class: time grid, guidance and bookkeeping; subclasses implement :meth:`step`."""

    def __init__(self, sigma_min: float = SIGMA_MIN):
        if not 0.0 <= sigma_min < 1.0:
            raise ValueError(f"sigma_min must be in [0, 1), got {sigma_min}")
        self.sigma_min = float(sigma_min)

    # --- one velocity evaluation (with guidance) --------------------------------------------------
    def _call(self, ctx: _Context, x: Any, t: float, cond: Any, kwargs: Mapping[str, Any]) -> Any:
        ctx.calls += 1
        return ctx.model_fn(x, model_time(t, ctx.ops.batch_size(x), ctx.ops.device(x)), cond, **kwargs)

    def _conditional(self, ctx: _Context, x: Any, t: float) -> Any:
        """The conditional velocity: on ``ctx.cond``, or the mean over the multidiffusion views."""
        if ctx.views is None:
            return self._call(ctx, x, t, ctx.cond, ctx.kwargs)
        n = ctx.num_views
        if ctx.repeated_kwargs is None:
            ctx.repeated_kwargs = {k: _repeat_input(v, n) for k, v in ctx.kwargs.items()}
        parts = ctx.ops.chunks(self._call(ctx, ctx.ops.repeat(x, n), t, ctx.views, ctx.repeated_kwargs), x, n)
        total = parts[0]
        for p in parts[1:]:
            total = total + p
        return total * (1.0 / n)  # exact for n = 2 copies of one velocity: (v + v) · 0.5 = v

    def velocity(self, ctx: _Context, x: Any, t: float) -> Any:
        """The (guided) velocity at ``(x, t)``."""
        g = ctx.guidance
        if not g.active(t):
            return self._conditional(ctx, x, t)
        if ctx.neg_cond is None:
            raise ValueError(
                f"guidance_strength={g.strength} at t={t:.4f} needs neg_cond (the unconditional input, e.g. "
                "trellis2.flow.null_condition_like(cond))"
            )
        if g.strength == 0.0:
            return self._call(ctx, x, t, ctx.neg_cond, ctx.kwargs)
        if ctx.views is not None:
            v_pos = self._conditional(ctx, x, t)
            v_neg = self._call(ctx, x, t, ctx.neg_cond, ctx.kwargs)
        elif g.batched:
            if ctx.doubled_kwargs is None:
                ctx.doubled_kwargs = {k: _duplicate_input(v) for k, v in ctx.kwargs.items()}
            out = self._call(ctx, ctx.ops.duplicate(x), t, batch_cat(ctx.cond, ctx.neg_cond), ctx.doubled_kwargs)
            v_pos, v_neg = ctx.ops.halves(out, x)
        else:
            v_pos = self._call(ctx, x, t, ctx.cond, ctx.kwargs)
            v_neg = self._call(ctx, x, t, ctx.neg_cond, ctx.kwargs)
        v = v_pos * g.strength + v_neg * (1.0 - g.strength)
        if g.rescale > 0:
            x0_pos = x0_from_velocity(x, t, v_pos, self.sigma_min)
            x0_cfg = x0_from_velocity(x, t, v, self.sigma_min)
            ratio = ctx.ops.per_sample_std(x0_pos) / ctx.ops.per_sample_std(x0_cfg)
            x0 = x0_cfg * ctx.ops.per_sample(ratio, x) * g.rescale + x0_cfg * (1.0 - g.rescale)
            v = velocity_from_x0(x, t, x0, self.sigma_min)
        return v

    def step(self, ctx: _Context, x: Any, t: float, t_prev: float) -> tuple[Any, Any]:
        """One step from ``t`` to ``t_prev``: ``(x at t_prev, velocity at (x, t))``."""
        raise NotImplementedError

    # --- the loop -----------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        model_fn: ModelFn,
        noise: Any,
        cond: Any = None,
        neg_cond: Any = None,
        *,
        steps: int = 50,
        guidance_strength: float = 1.0,
        guidance_rescale: float = 0.0,
        guidance_interval: Sequence[float] = (0.0, 1.0),
        rescale_t: float = 1.0,
        batched_cfg: bool = True,
        model_kwargs: Optional[Mapping[str, Any]] = None,
        ops: Optional[StateOps] = None,
        progress: bool = False,
        return_x0: bool = False,
        multi_mode: str = DEFAULT_MULTI_MODE,
    ) -> SampleOutput:
        """Integrate from ``noise`` (t = 1) to t = 0. See the module docstring for the parameters; ``cond``
        may be a list of conditions (used as ``multi_mode`` says)."""
        if multi_mode not in MULTI_MODES:
            raise ValueError(f"multi_mode must be one of {list(MULTI_MODES)}, got {multi_mode!r}")
        views = list(cond) if isinstance(cond, (list, tuple)) else [cond]
        if not views:
            raise ValueError("cond: an empty list of conditions")
        lo, hi = (float(v) for v in guidance_interval)
        if lo > hi:
            raise ValueError(f"guidance_interval must be [lo, hi] with lo <= hi, got {list(guidance_interval)}")
        if not 0.0 <= guidance_rescale <= 1.0:
            raise ValueError(f"guidance_rescale must be in [0, 1], got {guidance_rescale}")
        guidance = _Guidance(float(guidance_strength), float(guidance_rescale), (lo, hi), bool(batched_cfg))
        grid = time_grid(steps, rescale_t)
        ctx = _Context(model_fn, views[0], neg_cond, dict(model_kwargs or {}), ops or ops_for(noise), guidance)
        round_robin = len(views) > 1 and multi_mode == "stochastic"
        if round_robin and len(views) > len(grid) - 1:
            log.warning("stochastic multi-condition sampling: %d conditions over %d steps, conditions %d to %d are "
                        "never used", len(views), len(grid) - 1, len(grid) - 1, len(views) - 1)
        if len(views) > 1 and multi_mode == "multidiffusion":
            ctx.cond, ctx.views, ctx.num_views = None, _cat_conditions(views), len(views)
        x = noise
        x0_preds: Optional[list[Any]] = [] if return_x0 else None
        pairs = list(zip(grid[:-1], grid[1:]))
        for k, (t, t_prev) in enumerate(tqdm(pairs, desc=f"{type(self).__name__}", disable=not progress, leave=False)):
            if round_robin:  # k counts this call's steps: every call starts from the first condition
                ctx.cond = views[k % len(views)]
            x_next, v = self.step(ctx, x, t, t_prev)
            if x0_preds is not None:
                x0_preds.append(x0_from_velocity(x, t, v, self.sigma_min))
            x = x_next
        return SampleOutput(samples=x, timesteps=grid, model_calls=ctx.calls, x0_predictions=x0_preds)


@FLOW_SAMPLERS.register("euler")
class EulerSampler(FlowSampler):
    """First-order Euler steps (the official sampler)."""

    def step(self, ctx, x, t, t_prev):
        v = self.velocity(ctx, x, t)
        return x - v * (t - t_prev), v


@FLOW_SAMPLERS.register("heun")
class HeunSampler(FlowSampler):
    """Second-order Heun steps (Euler predictor, trapezoidal corrector): 2 evaluations per step."""

    def step(self, ctx, x, t, t_prev):
        v = self.velocity(ctx, x, t)
        x_pred = x - v * (t - t_prev)
        v_prev = self.velocity(ctx, x_pred, t_prev)
        return x - (v + v_prev) * (0.5 * (t - t_prev)), v


def build_flow_sampler(name: str, sigma_min: float = SIGMA_MIN) -> FlowSampler:
    """``FLOW_SAMPLERS[name](sigma_min=sigma_min)``."""
    return FLOW_SAMPLERS.get(name)(sigma_min=sigma_min)
