"""Built-in optimizers and learning-rate schedules, registered in ``OPTIMIZERS`` / ``LR_SCHEDULERS``.

A system config selects them by name: ``optimizer: {name: AdamW, lr: 1e-4, ...}`` and
``scheduler: {name: warmup_cosine, warmup_steps: ..., total_steps: ...}`` (or ``null``: constant rate).
A plugin adds its own with ``@OPTIMIZERS.register("name")`` (a class ``(params, **kwargs)``) or
``@LR_SCHEDULERS.register("name")`` (a function ``(optimizer, **kwargs) -> LRScheduler``, stepped per
optimizer step).
"""

from __future__ import annotations

import inspect
import math
from typing import Any, Iterable, Mapping, Optional

import torch

from trellis2.registry import LR_SCHEDULERS, OPTIMIZERS, UnknownPluginError

__all__ = ["DEFAULT_OPTIMIZER", "build_optimizer", "build_scheduler", "warmup_constant", "warmup_cosine"]

# the official setup: AdamW, lr 1e-4, no weight decay (used when a system is built without `optimizer`)
DEFAULT_OPTIMIZER = {"name": "AdamW", "lr": 1e-4, "weight_decay": 0.0}

for _name in ("AdamW", "Adam", "SGD", "RMSprop", "Adagrad", "Adamax", "NAdam", "RAdam"):
    OPTIMIZERS.add(_name, getattr(torch.optim, _name))


@LR_SCHEDULERS.register("warmup_constant")
def warmup_constant(optimizer: torch.optim.Optimizer, warmup_steps: int = 0) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup_steps`` optimizer steps, then the base rate."""
    warmup = int(warmup_steps)

    def factor(step: int) -> float:
        return min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


@LR_SCHEDULERS.register("warmup_cosine")
def warmup_cosine(
    optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int = 0, min_lr_ratio: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up, then a cosine decay to ``min_lr_ratio`` × the base rate at ``total_steps``."""
    warmup, total, floor = int(warmup_steps), int(total_steps), float(min_lr_ratio)
    if total <= warmup:
        raise ValueError(f"scheduler warmup_cosine: total_steps ({total}) must exceed warmup_steps ({warmup})")

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / (total - warmup))
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _bind(kind: str, name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
    try:
        inspect.signature(fn).bind(*args, **kwargs)
    except TypeError as exc:
        raise ValueError(f"{kind} {name!r}: {exc}; it accepts {inspect.signature(fn)}") from None
    return fn(*args, **kwargs)


def build_optimizer(params: Iterable, spec: Optional[Mapping[str, Any]]) -> torch.optim.Optimizer:
    """``OPTIMIZERS[spec["name"]](params, **rest)``; ``None`` gives :data:`DEFAULT_OPTIMIZER`."""
    spec = dict(DEFAULT_OPTIMIZER if spec is None else spec)
    name = spec.pop("name", None)
    try:
        cls = OPTIMIZERS.get(str(name))
    except UnknownPluginError as exc:
        raise ValueError(f"optimizer: {exc}") from None
    if "betas" in spec:
        spec["betas"] = tuple(spec["betas"])
    return _bind("optimizer", name, cls, params, **spec)


def build_scheduler(optimizer: torch.optim.Optimizer, spec: Optional[Mapping[str, Any]]):
    """``LR_SCHEDULERS[spec["name"]](optimizer, **rest)`` (stepped per optimizer step) or ``None``."""
    if spec is None:
        return None
    spec = dict(spec)
    name = spec.pop("name", None)
    try:
        fn = LR_SCHEDULERS.get(str(name))
    except UnknownPluginError as exc:
        raise ValueError(f"scheduler: {exc} (or null)") from None
    return _bind("scheduler", name, fn, optimizer, **spec)
