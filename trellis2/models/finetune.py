"""What a fine-tuning run trains (``conf/finetune/``): the modes, and the module names LoRA adapters may target.

OmegaConf-free and torch-free on purpose: ``python -m trellis2.train`` checks a ``finetune`` config with
:func:`check_finetune` before the training stack loads (a rank of 0 or an unknown target stops with status 2 in
about a second); whether the targets exist in the model is checked once it is built
(:mod:`trellis2.models.adapters`).

Modes: ``none`` (plain training), ``full`` (every weight trains, from ``init_from``), ``lora`` (the base weights
are frozen, low-rank adapters train). A LoRA target is a module name of the flow DiTs (the official names); it
matches every module whose path is the name or ends with ``.<name>`` (each block's). The groups
:data:`TARGET_GROUPS` stand for their members.
"""

from __future__ import annotations

from typing import Any, Mapping

__all__ = ["FINETUNE_MODES", "TARGET_GROUPS", "LORA_TARGETS", "FinetuneError", "lora_targets", "check_finetune"]

FINETUNE_MODES = ("none", "full", "lora")

TARGET_GROUPS: dict[str, tuple[str, ...]] = {
    "attention": ("self_attn.to_qkv", "self_attn.to_out", "cross_attn.to_q", "cross_attn.to_kv", "cross_attn.to_out"),
    "mlp": ("mlp.mlp.0", "mlp.mlp.2"),
    "adaln": ("adaLN_modulation.1",),
}
LORA_TARGETS: tuple[str, ...] = tuple(name for group in TARGET_GROUPS.values() for name in group)

_LORA_KEYS = ("mode", "rank", "alpha", "dropout", "targets")


class FinetuneError(ValueError):
    """A fine-tuning setting that cannot work (bad rank, unknown or absent targets, another base on resume)."""


def lora_targets(targets: Any) -> list[str]:
    """The module names of ``targets`` (names and groups), groups expanded, in order, without repeats."""
    if isinstance(targets, str) or not isinstance(targets, (list, tuple)) or not targets:
        raise FinetuneError(f"targets must be a non-empty list of module names or groups, got {targets!r}; "
                            f"known: {', '.join(LORA_TARGETS)} and the groups {', '.join(TARGET_GROUPS)}")
    names: list[str] = []
    for target in targets:
        members = TARGET_GROUPS.get(str(target), (str(target),))
        unknown = [m for m in members if m not in LORA_TARGETS]
        if unknown:
            raise FinetuneError(f"unknown target {target!r}; known module names: {', '.join(LORA_TARGETS)}; "
                                f"groups: {', '.join(f'{k} ({len(v)})' for k, v in TARGET_GROUPS.items())}")
        names += [m for m in members if m not in names]
    return names


def check_finetune(spec: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``finetune`` config, checked: ``{"mode": ...}`` and, for ``lora``, ``rank``, ``alpha``, ``dropout`` and
    ``targets`` (module names, groups expanded). ``None`` is plain training. Raises :class:`FinetuneError`."""
    spec = dict(spec or {"mode": "none"})
    mode = spec.get("mode")
    if mode not in FINETUNE_MODES:
        raise FinetuneError(f"mode={mode!r}: choose finetune=none | full | lora")
    if mode != "lora":
        extra = sorted(set(spec) - {"mode"})
        if extra:
            raise FinetuneError(f"{', '.join(extra)}: only finetune=lora takes these")
        return {"mode": mode}
    unknown = sorted(set(spec) - set(_LORA_KEYS))
    if unknown:
        raise FinetuneError(f"unknown keys {unknown}; finetune=lora takes {', '.join(_LORA_KEYS[1:])}")
    missing = [k for k in _LORA_KEYS if k not in spec]
    if missing:
        raise FinetuneError(f"finetune=lora needs {', '.join(missing)}")
    rank, alpha, dropout = spec["rank"], spec["alpha"], spec["dropout"]
    if isinstance(rank, bool) or not isinstance(rank, int) or rank <= 0:
        raise FinetuneError(f"rank={rank!r}: the adapter rank must be a positive integer")
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or alpha <= 0:
        raise FinetuneError(f"alpha={alpha!r}: must be a positive number (the update is scaled by alpha / rank)")
    if isinstance(dropout, bool) or not isinstance(dropout, (int, float)) or not 0.0 <= dropout < 1.0:
        raise FinetuneError(f"dropout={dropout!r}: must be in [0, 1)")
    return {"mode": "lora", "rank": int(rank), "alpha": alpha, "dropout": float(dropout),
            "targets": lora_targets(spec["targets"])}
