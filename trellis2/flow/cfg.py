"""Classifier-free guidance at training time: condition dropout and the null condition.

Official behaviour: with probability ``p_uncond`` = 0.1 per sample, the (dense, [B, L, C]) condition is
replaced by ``zeros_like(cond)``, a *constant*, not a learned token. :class:`NullCondition` is the
option of a learned null embedding instead. Conditions may be a tensor or a dict of tensors (one
dropout decision per sample, shared by all entries of the dict).
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence, Union

import torch
from torch import nn

__all__ = ["DEFAULT_P_UNCOND", "NullCondition", "null_condition_like", "cfg_dropout", "batch_cat"]

DEFAULT_P_UNCOND = 0.1
"""The official per-sample condition-dropout probability."""

Shape = Sequence[int]


class NullCondition(nn.Module):
    """A learned null condition: one embedding of ``shape`` (the per-sample condition shape, e.g.
    ``[L, C]``), or a dict ``{key: shape}`` for dict conditions. Initialised to zeros, i.e. to the
    official constant null condition."""

    def __init__(self, shape: Union[Shape, Mapping[str, Shape]]):
        super().__init__()
        if isinstance(shape, Mapping):
            self.embedding = nn.ParameterDict({k: nn.Parameter(torch.zeros(*map(int, s))) for k, s in shape.items()})
        else:
            self.embedding = nn.Parameter(torch.zeros(*map(int, shape)))

    def forward(self, batch_size: int) -> Union[torch.Tensor, dict[str, torch.Tensor]]:
        """The null condition of a batch: ``[batch_size, *shape]`` (or a dict of them)."""
        if isinstance(self.embedding, nn.ParameterDict):
            return {k: p.unsqueeze(0).expand(batch_size, *p.shape) for k, p in self.embedding.items()}
        return self.embedding.unsqueeze(0).expand(batch_size, *self.embedding.shape)


def _batch_size(cond: Any) -> int:
    if isinstance(cond, torch.Tensor):
        return cond.shape[0]
    if isinstance(cond, Mapping) and cond:
        sizes = {_batch_size(v) for v in cond.values()}
        if len(sizes) != 1:
            raise ValueError(f"condition dict entries disagree on the batch size: {sorted(sizes)}")
        return sizes.pop()
    raise TypeError(f"a condition must be a tensor or a non-empty dict of tensors, got {type(cond).__name__}")


def null_condition_like(cond: Any, null: Optional[NullCondition] = None) -> Any:
    """The null condition for ``cond``: ``zeros_like`` (official) or the learned ``null`` embedding."""
    if null is None:
        if isinstance(cond, torch.Tensor):
            return torch.zeros_like(cond)
        if isinstance(cond, Mapping):
            return {k: null_condition_like(v) for k, v in cond.items()}
        raise TypeError(f"a condition must be a tensor or a dict of tensors, got {type(cond).__name__}")
    out = null(_batch_size(cond))
    _check_like(out, cond)
    if isinstance(out, Mapping):
        return {k: out[k].to(cond[k].dtype) for k in cond}
    return out.to(cond.dtype)


def _check_like(null: Any, cond: Any) -> None:
    if isinstance(cond, Mapping):
        if not isinstance(null, Mapping) or set(null) != set(cond):
            raise ValueError(f"null condition keys {sorted(null) if isinstance(null, Mapping) else '(tensor)'} "
                             f"do not match the condition keys {sorted(cond)}")
        for k in cond:
            _check_like(null[k], cond[k])
    elif isinstance(null, Mapping) or null.shape != cond.shape:
        raise ValueError(f"null condition of shape {_describe(null)} does not match the condition shape {_describe(cond)}")


def _describe(x: Any) -> str:
    return "(dict)" if isinstance(x, Mapping) else str(tuple(x.shape))


def cfg_dropout(
    cond: Any,
    p: float = DEFAULT_P_UNCOND,
    generator: Optional[torch.Generator] = None,
    null: Optional[NullCondition] = None,
) -> tuple[Any, torch.Tensor]:
    """Replace the condition of each sample by the null condition with probability ``p``.

    Returns ``(condition, dropped)`` with ``dropped`` a (B,) bool tensor on the condition's device.
    Gradients flow into a learned ``null``.
    """
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"cfg dropout probability must be in [0, 1], got {p}")
    b = _batch_size(cond)
    first = cond if isinstance(cond, torch.Tensor) else next(iter(cond.values()))
    draw_device = generator.device if generator is not None else first.device
    dropped = (torch.rand(b, generator=generator, device=draw_device) < p).to(first.device)
    nulls = null_condition_like(cond, null)

    def pick(c: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        return torch.where(dropped.view(-1, *([1] * (c.dim() - 1))), n, c)

    if isinstance(cond, Mapping):
        return {k: pick(cond[k], nulls[k]) for k in cond}, dropped
    return pick(cond, nulls), dropped


def batch_cat(a: Any, b: Any) -> Any:
    """Concatenate two conditions (or model inputs) along the batch: tensors, dicts of them, or None.

    Used to run the conditional and the unconditional pass of CFG as one forward. A ``b`` with a
    leading dimension of 1 is expanded to ``a``'s batch size.
    """
    if a is None and b is None:
        return None
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        if b.shape[0] == 1 and a.shape[0] != 1:
            b = b.expand(a.shape[0], *b.shape[1:])
        if a.shape[1:] != b.shape[1:]:
            raise ValueError(f"cannot batch conditions of shapes {tuple(a.shape)} and {tuple(b.shape)}")
        return torch.cat([a, b.to(a.dtype)], 0)
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        if set(a) != set(b):
            raise ValueError(f"cannot batch condition dicts with keys {sorted(a)} and {sorted(b)}")
        return {k: batch_cat(a[k], b[k]) for k in a}
    raise TypeError(
        f"cannot batch {type(a).__name__} with {type(b).__name__}; use batched_cfg=False (serial passes)"
    )
