"""``FlowMatchingSystem``: the generic rectified-flow training system (registered as ``flow_matching``).

It owns a denoiser ``self.model`` (a MODELS name, called ``model(x_t, 1000·t, cond, **kwargs)`` and
predicting the velocity), a training timestep sampler (``TIMESTEP_SAMPLERS`` by name), CFG condition
dropout, the loss and the sampler used by :meth:`FlowMatchingSystem.sample`. Conventions and defaults
are the official TRELLIS.2 ones (see :mod:`trellis2.flow`):

* ``x_t = (1 − t)·x0 + (σ + (1 − σ)·t)·ε``, target ``(1 − σ)·ε − x0``, loss = MSE over all entries of
  the batch (dense: every element; sparse: every token × channel, so larger objects weigh more);
* condition dropout ``p_uncond`` = 0.1 per sample to the null condition: zeros (official) or a learned
  embedding (``null_condition: learned`` with ``cond_shape``; it lives in this system's state dict);
* the loss is also logged per t-bin (``train/loss_bin_k``, k = 0..9 for ``k/10 ≤ t < (k+1)/10``) as the
  mean over the samples of the last ``log_every_n_steps`` steps (all ranks) that fell in the bin; bins
  without samples are not logged. ``val/loss_bin_k`` likewise per validation epoch.

Subclasses turn a batch into a :class:`FlowInputs` (``x0``, ``cond``, model kwargs) by overriding
:meth:`FlowMatchingSystem.flow_inputs`; the default reads ``batch["x0"]``, ``batch.get("cond")`` and
``batch.get("model_kwargs")``. ``x0`` is a dense (B, ...) tensor or a :class:`~trellis2.sparse.SparseTensor`.
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence, Union

import torch
from torch import nn

from trellis2.flow import (
    DEFAULT_NUM_BINS,
    DEFAULT_P_UNCOND,
    SIGMA_MIN,
    TIME_SCALE,
    BinAccumulator,
    FlowSampler,
    NullCondition,
    SampleOutput,
    build_flow_sampler,
    build_timestep_sampler,
    cfg_dropout,
    diffuse,
    null_condition_like,
    ops_for,
    velocity_target,
)
from trellis2.models.loading import load_model
from trellis2.registry import FLOW_SAMPLERS, SYSTEMS
from trellis2.systems.base import TrainingSystem

__all__ = ["FlowInputs", "FlowMatchingSystem", "FrozenModules", "conditioner_tokens", "load_frozen_module"]

log = logging.getLogger(__name__)

_NULL_KINDS = ("zeros", "learned")
# sample() arguments that are not per-config sampler parameters
_CALL_ONLY = {"model_fn", "noise", "cond", "neg_cond", "model_kwargs", "ops", "progress", "return_x0"}


@dataclass
class FlowInputs:
    """What one batch contributes: the clean state, the condition and extra model inputs."""

    x0: Any
    cond: Any = None
    model_kwargs: dict[str, Any] = field(default_factory=dict)


class FrozenModules:
    """Frozen helper modules of a flow system (image conditioner, VAE encoders/decoders), kept out of its
    module tree, so out of its state dict, optimizer and EMA. :class:`FlowMatchingSystem` moves them with
    itself (device, dtype) and keeps them in eval mode."""

    def __init__(self, **modules: Optional[nn.Module]):
        self.modules = {k: m for k, m in modules.items() if m is not None}
        for m in self.modules.values():
            m.requires_grad_(False)
            m.eval()

    def get(self, name: str) -> Optional[nn.Module]:
        return self.modules.get(name)


def conditioner_tokens(batch: Mapping[str, Any], conditioner: Optional[nn.Module], what: str) -> torch.Tensor:
    """Condition tokens (B, N, C) of an image-conditioned batch, in fp32: its pre-computed ``cond``, or the
    frozen ``conditioner`` on its ``image``; ``what`` names the system in errors."""
    if "cond" in batch:
        cond = batch["cond"]
    elif "image" in batch:
        if conditioner is None:
            raise ValueError(f"{what}: the batch holds `image` but no conditioner is configured")
        cond = conditioner(batch["image"])
    else:
        raise KeyError(f"{what}: a batch needs an `image` or pre-computed `cond`, got {sorted(batch)}")
    return cond.float()


def load_frozen_module(spec: Optional[Mapping[str, Any]], weights: Optional[str], what: str,
                       export: str = "decoder") -> Optional[nn.Module]:
    """A frozen module of a system config: its MODELS ``spec`` with ``weights`` (a weights file, or a training
    checkpoint holding the ``export`` module), or, without a spec, the export or training checkpoint
    ``weights`` alone; nothing given: ``None``; no weights: random init (with a warning)."""
    if spec is None and not weights:
        return None
    if not weights:
        log.warning("%s: no weights given; it keeps its random initialisation", what)
        return load_model(spec, what=what)
    if spec is None:
        return load_model(weights, export=export, what=what)
    return load_model(spec, weights=weights, export=export, strict=False, what=what)


@SYSTEMS.register("flow_matching")
class FlowMatchingSystem(TrainingSystem):
    """Generic flow-matching system.

    Args:
        model: the denoiser config ``{name: <MODELS name>, ...}``.
        timestep_sampler: a ``TIMESTEP_SAMPLERS`` name or ``{name, **kwargs}`` (e.g.
            ``{name: logit_normal, mean: 1.0, std: 1.0}`` for the SS flow).
        p_uncond: per-sample probability of replacing the condition by the null condition.
        null_condition: ``zeros`` (official) or ``learned``.
        cond_shape: per-sample condition shape (``[L, C]``, or ``{key: shape}`` for dict conditions);
            needed by ``null_condition: learned``.
        sigma_min: σ of the path (official 1e-5).
        sampler: ``{name: <FLOW_SAMPLERS name>, **params}`` for :meth:`sample` (``steps``,
            ``guidance_strength``, ``guidance_rescale``, ``guidance_interval``, ``rescale_t``,
            ``batched_cfg``); unset parameters take the sampler's defaults.
        loss_bins: number of t-bins of the per-bin loss log.
        Other arguments: see :class:`~trellis2.systems.base.TrainingSystem`.
    """

    def __init__(
        self,
        model: Mapping[str, Any],
        optimizer: Optional[Mapping[str, Any]] = None,
        scheduler: Optional[Mapping[str, Any]] = None,
        grad_checkpointing: Optional[bool] = None,
        seed: int = 0,
        timestep_sampler: Union[str, Mapping[str, Any]] = "uniform",
        p_uncond: float = DEFAULT_P_UNCOND,
        null_condition: str = "zeros",
        cond_shape: Optional[Union[Sequence[int], Mapping[str, Sequence[int]]]] = None,
        sigma_min: float = SIGMA_MIN,
        sampler: Optional[Mapping[str, Any]] = None,
        loss_bins: int = DEFAULT_NUM_BINS,
    ):
        super().__init__(model, optimizer, scheduler, grad_checkpointing, seed)
        self.model = load_model(self.model_config, what="model")
        self.timestep_sampler = build_timestep_sampler(timestep_sampler)
        if not 0.0 <= p_uncond <= 1.0:
            raise ValueError(f"p_uncond must be in [0, 1], got {p_uncond}")
        self.p_uncond = float(p_uncond)
        if null_condition not in _NULL_KINDS:
            raise ValueError(f"null_condition must be one of {list(_NULL_KINDS)}, got {null_condition!r}")
        self.null_embedding: Optional[NullCondition] = None
        if null_condition == "learned":
            if cond_shape is None:
                raise ValueError("null_condition: learned needs cond_shape (the per-sample condition shape, e.g. [L, C])")
            self.null_embedding = NullCondition(cond_shape)
        if not 0.0 <= sigma_min < 1.0:
            raise ValueError(f"sigma_min must be in [0, 1), got {sigma_min}")
        self.sigma_min = float(sigma_min)
        self.sampler_name, self.sampler_params = _sampler_spec(sampler)
        self.flow_sampler: FlowSampler = build_flow_sampler(self.sampler_name, self.sigma_min)
        self.loss_bins = int(loss_bins)
        self._train_bins = BinAccumulator(self.loss_bins)
        self._val_bins = BinAccumulator(self.loss_bins)
        self.frozen = FrozenModules()  # subclasses set their conditioner / VAE parts
        self._validation_generated = False  # validate_generation ran in this validation epoch

    # --- frozen helpers follow the system across devices/dtypes -------------------------------------
    def _apply(self, fn, *args, **kwargs):
        super()._apply(fn, *args, **kwargs)
        for m in self.frozen.modules.values():
            m._apply(fn, *args, **kwargs)
        return self

    def train(self, mode: bool = True):
        super().train(mode)
        for m in self.frozen.modules.values():
            m.eval()
        return self

    # --- hooks for subclasses -----------------------------------------------------------------------
    def flow_inputs(self, batch: Any) -> FlowInputs:
        """``(x0, cond, model kwargs)`` of a batch; the default reads the keys ``x0``, ``cond``, ``model_kwargs``."""
        if not isinstance(batch, Mapping) or "x0" not in batch:
            got = sorted(batch) if isinstance(batch, Mapping) else type(batch).__name__
            raise KeyError(f"{type(self).__name__}: the batch needs an 'x0' entry (got {got}); "
                           "or override flow_inputs()")
        return FlowInputs(batch["x0"], batch.get("cond"), dict(batch.get("model_kwargs") or {}))

    def denoise(self, x_t: Any, t_scaled: torch.Tensor, cond: Any, **model_kwargs: Any) -> Any:
        """The velocity prediction; ``t_scaled`` = 1000·t."""
        return self.model(x_t, t_scaled, cond, **model_kwargs)

    def null_condition_like(self, cond: Any) -> Any:
        """The null condition for ``cond`` (the unconditional input of CFG)."""
        return null_condition_like(cond, self.null_embedding)

    # --- loss ---------------------------------------------------------------------------------------
    def flow_loss(self, inputs: FlowInputs, generator: torch.Generator, train: bool) -> dict[str, torch.Tensor]:
        """``{loss, t, per_sample}``: the batch MSE, the sampled times and the per-sample MSE.

        Times, noise and (when ``train``) condition dropout are drawn from ``generator``."""
        x0, cond = inputs.x0, inputs.cond
        ops = ops_for(x0)
        t = self.timestep_sampler(ops.batch_size(x0), generator=generator, device=ops.device(x0))
        noise = ops.randn_like(x0, generator)
        x_t = diffuse(x0, t, noise, self.sigma_min)
        target = velocity_target(x0, noise, self.sigma_min)
        if train and cond is not None and self.p_uncond > 0:
            cond, _ = cfg_dropout(cond, self.p_uncond, generator, self.null_embedding)
        pred = self.denoise(x_t, TIME_SCALE * t, cond, **inputs.model_kwargs)
        return {"loss": ops.mse(pred, target), "t": t, "per_sample": ops.per_sample_mse(pred, target).detach()}

    def training_step(self, batch, batch_idx):
        inputs = self.flow_inputs(batch)
        terms = self.flow_loss(inputs, self.step_generator(), train=True)
        batch_size = ops_for(inputs.x0).batch_size(inputs.x0)
        self.log("train/loss", terms["loss"].detach(), on_step=True, on_epoch=False, prog_bar=True, batch_size=batch_size)
        self._train_bins.update(terms["t"], terms["per_sample"])
        trainer = self._trainer
        if trainer is not None and (self.global_step + 1) % max(1, trainer.log_every_n_steps) == 0:
            self._log_bins("train", self._train_bins, on_step=True)
        return terms["loss"]

    def on_validation_epoch_start(self) -> None:
        self._validation_generated = False

    def validation_step(self, batch, batch_idx):
        """The loss at fixed draws; then, on the epoch's first batch and when :meth:`generates_in_validation`,
        :meth:`validate_generation` (samples, decodes and logs). A padding batch (``is_padding``, equal step
        counts on every rank) is skipped."""
        if isinstance(batch, Mapping) and batch.get("is_padding"):
            return
        inputs = self.flow_inputs(batch)
        device = ops_for(inputs.x0).device(inputs.x0)
        generator = torch.Generator(device=device).manual_seed(self.seed * 1_000_003 + batch_idx)  # same draws every epoch
        with torch.no_grad():
            terms = self.flow_loss(inputs, generator, train=False)
        batch_size = ops_for(inputs.x0).batch_size(inputs.x0)
        self.log("val/loss", terms["loss"], on_step=False, on_epoch=True, sync_dist=True, batch_size=batch_size)
        self._val_bins.update(terms["t"], terms["per_sample"])
        if not self._validation_generated and self.generates_in_validation():
            self._validation_generated = True
            with torch.no_grad():
                self.validate_generation(batch, inputs)

    def generates_in_validation(self) -> bool:
        """Whether :meth:`validate_generation` runs (once per validation epoch); subclasses that generate say so."""
        return False

    def validate_generation(self, batch: Any, inputs: FlowInputs) -> None:
        """Generate from the first validation batch and log what the samples score (subclass hook)."""
        raise NotImplementedError(f"{type(self).__name__} generates in validation but has no validate_generation()")

    def on_validation_epoch_end(self) -> None:
        self._log_bins("val", self._val_bins, on_step=False)

    def _log_bins(self, prefix: str, bins: BinAccumulator, on_step: bool) -> None:
        if not bins:
            return
        sums, counts = bins.sums, bins.counts
        if self._trainer is not None and self.trainer.world_size > 1:
            sums = self.trainer.strategy.reduce(sums.clone(), reduce_op="sum")
            counts = self.trainer.strategy.reduce(counts.clone(), reduce_op="sum")
        means = sums / counts.clamp_min(1)
        present = (counts > 0).tolist()
        values = {f"{prefix}/loss_bin_{k}": means[k] for k in range(self.loss_bins) if present[k]}
        self.log_dict(values, on_step=on_step, on_epoch=not on_step, sync_dist=False)
        bins.reset()

    # --- sampling -----------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        noise: Any,
        cond: Any = None,
        neg_cond: Any = None,
        *,
        model_kwargs: Optional[Mapping[str, Any]] = None,
        progress: bool = False,
        return_x0: bool = False,
        **overrides: Any,
    ) -> SampleOutput:
        """Sample from ``noise`` (t = 1) with the configured sampler; ``overrides`` replace its parameters.

        ``neg_cond`` defaults to :meth:`null_condition_like` of ``cond``. The model is used in its current
        mode (call ``eval()`` first outside validation)."""
        params = {**self.sampler_params, **overrides}
        _check_sampler_params(self.sampler_name, params)
        if neg_cond is None and cond is not None:
            neg_cond = self.null_condition_like(cond)
        return self.flow_sampler.sample(
            self.denoise, noise, cond, neg_cond, model_kwargs=model_kwargs, progress=progress, return_x0=return_x0,
            **params,
        )


def _sampler_spec(spec: Optional[Mapping[str, Any]]) -> tuple[str, dict[str, Any]]:
    spec = dict(spec or {"name": "euler"})
    name = spec.pop("name", "euler")
    FLOW_SAMPLERS.get(name)  # unknown names fail here, listing the known ones
    if "guidance_interval" in spec:
        spec["guidance_interval"] = tuple(spec["guidance_interval"])
    _check_sampler_params(name, spec)
    return name, spec


def _check_sampler_params(name: str, params: Mapping[str, Any]) -> None:
    accepted = [p for p in inspect.signature(FLOW_SAMPLERS.get(name).sample).parameters if p not in _CALL_ONLY | {"self"}]
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ValueError(f"sampler {name!r}: unknown parameters {unknown}; accepted: {accepted}")
