"""The start-up check of ``python -m trellis2.train``: the command line's overrides are composed once before
the training stack (torch, Lightning, the plugins) loads, so a misspelled or unknown key stops with status 2
in about a second rather than after ten seconds of imports. Hydra and OmegaConf only.

The checks that need the plugins (names, signatures, data paths, weights files) are in
:mod:`trellis2.train.build`.
"""

from __future__ import annotations

import difflib
import os
import sys
from pathlib import Path
from typing import Optional, Sequence

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from trellis2.models.finetune import FinetuneError, check_finetune
from trellis2.train.config import (CONFIG_DIR, CONFIG_NAME, EXIT_CONFIG_ERROR, ConfigError, compose_config,
                                   normalize_overrides, to_plain)

__all__ = [
    "HYDRA_FLAGS_WITHOUT_RUN",
    "known_top_level_keys",
    "check_top_level_keys",
    "check_finetune_config",
    "precheck",
    "exit_on_config_error",
]

_GLOBAL_GROUPS = ("experiment", "debug", "debug_setup")  # `# @package _global_` groups: no key of their own


def known_top_level_keys(config_dir: Optional[Path] = None) -> list[str]:
    """Top-level keys a run may have: those of ``train.yaml`` and its config groups (an experiment or
    preset adds values under these; a new top-level key must be declared in ``train.yaml``)."""
    raw = OmegaConf.load(Path(config_dir or CONFIG_DIR) / f"{CONFIG_NAME}.yaml")
    keys = {str(k) for k in raw.keys() if k not in ("defaults", "hydra")}
    for entry in raw.get("defaults") or []:
        if not isinstance(entry, (dict, DictConfig)):
            continue
        for item in entry:
            words = str(item).split()
            group = words[-1].split("@")[0].split("/")[0]
            if group not in _GLOBAL_GROUPS and "@_global_" not in str(item):
                keys.add(group)
    return sorted(keys)


def check_top_level_keys(cfg: DictConfig) -> None:
    known = set(known_top_level_keys())
    for key in cfg.keys():
        if key == "hydra" or key in known:
            continue
        close = difflib.get_close_matches(str(key).replace("_", "."), known, n=1, cutoff=0.5)
        close = close or difflib.get_close_matches(str(key).split("_")[0], known, n=1, cutoff=0.6)
        hint = f"; did you mean `{close[0]}`?" if close else ""
        raise ConfigError(
            f"unknown top-level key `{key}`{hint} Known keys: {', '.join(sorted(known))} "
            "(a new key must be declared in conf/train.yaml)"
        )


def check_finetune_config(cfg: DictConfig) -> dict:
    """The run's ``finetune`` settings, checked (:func:`trellis2.models.finetune.check_finetune`) with what LoRA
    needs of the trainer: adapters stay fp32 (no ``*-true`` half precision, which casts every parameter) and
    FSDP writes full checkpoints (a sharded one would ask for the frozen base weights on resume)."""
    try:
        spec = check_finetune(to_plain(cfg.get("finetune")))
    except FinetuneError as exc:
        raise ConfigError(f"finetune: {exc}") from None
    if spec["mode"] != "lora":
        return spec
    trainer = cfg.get("trainer") or {}
    precision = str(trainer.get("precision"))
    if precision.endswith("-true") and precision not in ("32-true", "64-true"):
        raise ConfigError(f"finetune=lora keeps its adapters in fp32, trainer.precision={precision} casts every "
                          "parameter: use trainer/precision=bf16_mixed (the flow experiments' default) or fp32")
    strategy = trainer.get("strategy")
    if isinstance(strategy, (dict, DictConfig)) and strategy.get("state_dict_type") == "sharded":
        raise ConfigError("finetune=lora with trainer.strategy.state_dict_type=sharded: use full (a LoRA "
                          "checkpoint holds the adapters only, it is small)")
    return spec


HYDRA_FLAGS_WITHOUT_RUN = ("--help", "-h", "--hydra-help", "--info", "-i", "--shell-completion", "-sc", "-m", "--multirun",
                            "--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd", "--experimental-rerun")
_HYDRA_FLAGS_WITH_VALUE = ("--cfg", "-c", "--package", "-p")


def precheck(overrides: Sequence[str]) -> Optional[str]:
    """Compose the command line's overrides once before Hydra starts the job, so that a key Hydra
    cannot apply (a typo, a missing `+`) is a configuration error (exit 2) rather than Hydra's exit 1.
    Returns the error message or ``None``."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    values, skip = [], False
    for arg in overrides:
        if skip:
            skip = False
        elif arg in _HYDRA_FLAGS_WITH_VALUE:
            skip = True
        elif not arg.startswith("-"):
            values.append(arg)
    try:
        parsed = OverridesParser.create().parse_overrides(values)
    except Exception as exc:  # noqa: BLE001 - a malformed override
        return str(exc)
    if any(o.is_sweep_override() for o in parsed):
        return None  # a sweep: Hydra checks each job itself
    try:
        cfg = compose_config([v for v in values if not v.startswith("hydra.")], output_dir=os.devnull)
        check_top_level_keys(cfg)
        check_finetune_config(cfg)
        cfg.get("init_from")  # resolved here: a recipe that starts from an earlier run names it at once
    except ConfigError as exc:
        return str(exc)
    except OmegaConfBaseException as exc:  # a resolver's ConfigError arrives wrapped (as the context)
        inner = exc.__cause__ or exc.__context__
        return str(inner if isinstance(inner, ConfigError) else exc)
    return None


def exit_on_config_error(argv: Sequence[str]) -> list[str]:
    """The command line's overrides, normalised; exit with status 2 when they do not compose."""
    argv = normalize_overrides(argv)
    if not any(flag in argv for flag in HYDRA_FLAGS_WITHOUT_RUN):
        error = precheck(argv)
        if error is not None:
            print(f"trellis2.train: configuration error: {error}", file=sys.stderr)
            sys.exit(EXIT_CONFIG_ERROR)
    return argv
