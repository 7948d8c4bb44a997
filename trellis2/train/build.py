"""Objects from a composed training config: the checks that need the registries (plugin names and
arguments, Lightning's own classes, backends, data paths, weights files), then the data module, system,
callbacks, loggers and Lightning trainer (with its FSDP strategy for ``trainer=fsdp``).
"""

from __future__ import annotations

import difflib
import inspect
import logging
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import hydra
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ProgressBar
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from trellis2.models.dit import FlowDiT
from trellis2.registry import (
    ATTENTION_BACKENDS,
    CALLBACKS,
    DATAMODULES,
    MODELS,
    SPARSE_CONV_BACKENDS,
    SYSTEMS,
    UnknownPluginError,
)
from trellis2.render.losses import lpips_weight_paths
from trellis2.sparse.backends import get_default_backend
from trellis2.train.checks import check_finetune_config, check_top_level_keys
from trellis2.train.config import ConfigError, open_struct, to_plain
from trellis2.train.fsdp import CPUFSDPStrategy, block_classes

__all__ = ["MANIFEST_NAMES", "BLOCKS_POLICY", "validate", "resolve_backends", "fsdp_block_set", "build"]

log = logging.getLogger(__name__)

# Lightning's own objects may be built from `_target_`; everything of trellis2 goes through a registry.
_TARGET_PREFIXES = ("lightning.", "pytorch_lightning.", "torch.")


# --- validation ----------------------------------------------------------------------------------
def _check_signature(kind: str, name: str, cls: Any, kwargs: Mapping[str, Any]) -> None:
    try:
        inspect.signature(cls).bind(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{kind} {name!r}: {exc}; it accepts {inspect.signature(cls)}") from None


def _named_plugin(kind: str, registry, spec: Any, key: str):
    if not isinstance(spec, Mapping) or not spec.get("name"):
        raise ConfigError(f"{key}: needs a `name` key naming a registered {registry.kind}; known: {', '.join(registry.names())}")
    try:
        cls = registry.get(spec["name"])
    except UnknownPluginError as exc:
        raise ConfigError(f"{key}.name: {exc}") from None
    kwargs = {k: v for k, v in spec.items() if k != "name"}
    return cls, kwargs


def _check_target(key: str, spec: Mapping[str, Any]) -> None:
    target = str(spec.get("_target_", ""))
    if not target.startswith(_TARGET_PREFIXES):
        raise ConfigError(
            f"{key}._target_={target!r}: `_target_` is only for Lightning's own objects; register a trellis2 "
            "plugin and select it with `name:` instead"
        )


def _model_names(model_cfg: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(config key, MODELS name) pairs of a model config: ``{name: ...}`` or ``{part: {name: ...}}``."""
    if "name" in model_cfg:
        return [("model.name", model_cfg["name"])]
    return [(f"model.{k}.name", v["name"]) for k, v in model_cfg.items() if isinstance(v, Mapping) and "name" in v]


MANIFEST_NAMES = ("manifest.parquet", "manifest.json")


def _lightning_class(key: str, spec: Mapping[str, Any]):
    try:
        return hydra.utils.get_class(str(spec["_target_"]))
    except Exception as exc:  # noqa: BLE001 - a bad class path is a configuration error
        raise ConfigError(f"{key}._target_={spec['_target_']!r}: cannot import it ({exc})") from None


def _check_lightning_kwargs(key: str, spec: Mapping[str, Any], extra: Sequence[str] = ()) -> None:
    cls = _lightning_class(key, spec)
    kwargs = {k: v for k, v in spec.items() if not k.startswith("_")}
    kwargs.update({name: None for name in extra})
    try:
        inspect.signature(cls).bind(**kwargs)
    except TypeError as exc:
        params = [n for n in inspect.signature(cls).parameters if n not in ("self", "args", "kwargs")]
        unknown = [k for k in kwargs if k not in params]
        hint = ""
        if unknown:
            close = difflib.get_close_matches(unknown[0], params, n=1)
            hint = f"; did you mean `{key}.{close[0]}`?" if close else ""
        raise ConfigError(f"{key}: {exc}{hint}") from None


def _check_data_paths(data: Mapping[str, Any]) -> None:
    """A data module reading prepared shards (`path`/`datasets`) needs them before anything starts."""
    if data.get("synthetic"):
        return  # made on first use (prepare_data)
    entries = []
    if data.get("path") is not None:
        entries.append(("data.path", data["path"]))
    for i, spec in enumerate(data.get("datasets") or []):
        entries.append((f"data.datasets[{i}].path", spec.get("path") if isinstance(spec, Mapping) else spec))
    for key, value in entries:
        path = Path(str(value))
        manifest = path if path.is_file() else next((path / n for n in MANIFEST_NAMES if (path / n).is_file()), None)
        if not path.exists():
            raise ConfigError(
                f"{key}={value}: no such directory. Point {key} at prepared shards, or make them with "
                f"`python -m trellis2.data.prepare inputs=[<meshes>] output={value}`"
            )
        if manifest is None:
            raise ConfigError(
                f"{key}={value}: not a prepared dataset (no {' or '.join(MANIFEST_NAMES)} in it); make it with "
                f"`python -m trellis2.data.prepare inputs=[<meshes>] output={value}`"
            )


def _check_lpips_weights(system: Mapping[str, Any]) -> None:
    render = system.get("render")
    if not isinstance(render, Mapping) or not render.get("lpips") or render.get("lpips_pretrained") in (None, False, "auto"):
        return
    tried = lpips_weight_paths(render.get("lpips_path"))
    if not any(path.is_file() for path in tried):
        raise ConfigError(
            "system.render.lpips_pretrained=true: the LPIPS loss needs the VGG16 trunk weights "
            f"({tried[-1].name}), not found at: {', '.join(str(p) for p in tried)}. Put the file at one of "
            "these paths or set system.render.lpips_path=FILE; for a smoke run without them set "
            "system.render.lpips_pretrained=false (random trunk) or auto (random where the weights are missing)"
        )


def resolve_backends(cfg: DictConfig) -> DictConfig:
    """Check ``sparse.backend`` / ``attention.backend`` (and their per-model entries) against the
    registries and write the names the run uses into the config (so ``config.yaml`` records them).

    ``sparse.backend: null`` falls back to :func:`trellis2.sparse.backends.get_default_backend` (the
    environment variable ``TRELLIS2_SPARSE_BACKEND``, then ``torch``); ``attention.backend: null`` leaves
    every model its own default.
    """
    cfg = cfg.copy()
    sparse = cfg.get("sparse") or {}
    attention = cfg.get("attention") or {}
    model_parts = {key.split(".")[1] if key.count(".") == 2 else "model" for key, _ in _model_names(to_plain(cfg.model) or {})}
    checks = [("sparse", SPARSE_CONV_BACKENDS, sparse), ("attention", ATTENTION_BACKENDS, attention)]
    resolved: dict[str, Any] = {}
    for group, registry, node in checks:
        default = node.get("backend")
        if group == "sparse" and default is None:
            default = get_default_backend()
        per_model = dict(to_plain(node.get("per_model")) or {})
        for key, name in [(f"{group}.backend", default)] + [(f"{group}.per_model.{k}", v) for k, v in per_model.items()]:
            if name is None:
                continue
            try:
                registry.get(str(name))
            except UnknownPluginError as exc:
                raise ConfigError(f"{key}={name}: {exc}") from None
        unknown = [k for k in per_model if k not in model_parts]
        if unknown:
            raise ConfigError(
                f"{group}.per_model.{unknown[0]}: this run has no model `{unknown[0]}`; its models: {', '.join(sorted(model_parts))}"
            )
        resolved[group] = {"backend": default, "per_model": per_model}
    with open_struct(cfg):
        cfg.sparse = resolved["sparse"]
        cfg.attention = resolved["attention"]
        if resolved["attention"]["backend"] is not None or resolved["attention"]["per_model"]:
            model = cfg.model
            parts = [("model", model)] if "name" in model else [(k, model[k]) for k in model if isinstance(model[k], DictConfig) and "name" in model[k]]
            for part, spec in parts:
                name = resolved["attention"]["per_model"].get(part, resolved["attention"]["backend"])
                accepts = "attn_backend" in inspect.signature(MODELS.get(spec.name)).parameters
                if name is not None and accepts and spec.get("attn_backend") is None:
                    spec.attn_backend = name
    return cfg


def validate(cfg: DictConfig) -> None:
    """Check the whole of ``cfg`` before anything is built; a :class:`ConfigError` names the key."""
    check_top_level_keys(cfg)
    check_finetune_config(cfg)
    try:
        OmegaConf.to_container(cfg.paths, resolve=True)
    except OmegaConfBaseException as exc:
        raise ConfigError(
            f"paths: cannot resolve the output directory ({exc}); outside `python -m trellis2.train` "
            "set paths.output_dir"
        ) from None
    for group in ("data", "model", "system", "trainer"):
        if cfg.get(group) is None:
            raise ConfigError(f"`{group}` is not set; choose a recipe with +experiment=NAME or set {group}=...")
    data, model, system = to_plain(cfg.data), to_plain(cfg.model), to_plain(cfg.system)
    _named_plugin("data", DATAMODULES, data, "data")
    _named_plugin("system", SYSTEMS, system, "system")
    names = _model_names(model)
    if not names:
        raise ConfigError("model: needs `name` (a MODELS name) or sub-configs with `name` (e.g. encoder/decoder)")
    for key, name in names:
        if name not in MODELS:
            raise ConfigError(f"{key}: unknown model {name!r}; known model names: {', '.join(MODELS.names())}")
    for key, spec in (to_plain(cfg.get("callbacks")) or {}).items():
        if spec is None:
            continue
        if "_target_" in spec:
            _check_target(f"callbacks.{key}", spec)
            _check_lightning_kwargs(f"callbacks.{key}", spec)
        else:
            cls, kwargs = _named_plugin("callback", CALLBACKS, spec, f"callbacks.{key}")
            _check_signature("callback", spec["name"], cls, kwargs)
    for key, spec in (to_plain(cfg.get("logger")) or {}).items():
        if spec is not None:
            _check_target(f"logger.{key}", spec)
            _check_lightning_kwargs(f"logger.{key}", spec)
    trainer = to_plain(cfg.trainer)
    _check_target("trainer", trainer)
    _check_lightning_kwargs("trainer", trainer, extra=("callbacks", "logger"))
    callbacks = to_plain(cfg.get("callbacks")) or {}
    adaptive = any(spec and spec.get("name") == "adaptive_grad_clip" for spec in callbacks.values())
    if adaptive and trainer.get("gradient_clip_val"):
        raise ConfigError(
            "trainer.gradient_clip_val and the adaptive_grad_clip callback would clip twice; "
            "set trainer.gradient_clip_val=null or callbacks.grad_clip=null"
        )
    dm_cls, dm_kwargs = _named_plugin("data", DATAMODULES, data, "data")
    _check_signature("data module", data["name"], dm_cls, dm_kwargs)
    sys_cls, sys_kwargs = _named_plugin("system", SYSTEMS, system, "system")
    _check_signature("system", system["name"], sys_cls, {"model": model, **sys_kwargs})
    _check_data_paths(data)
    _check_lpips_weights(system)
    resolve_backends(cfg)


# --- construction --------------------------------------------------------------------------------
def _build_callbacks(cfg: DictConfig) -> list:
    has_logger = any(spec is not None for spec in (to_plain(cfg.get("logger")) or {}).values())
    callbacks = []
    for key, spec in (to_plain(cfg.get("callbacks")) or {}).items():
        if spec is None:
            continue
        if "_target_" in spec:
            callback = hydra.utils.instantiate(spec, _convert_="all")
            if isinstance(callback, LearningRateMonitor) and not has_logger:
                log.info("callbacks.%s: no logger configured, learning-rate monitor dropped", key)
                continue
        else:
            cls, kwargs = _named_plugin("callback", CALLBACKS, spec, f"callbacks.{key}")
            _check_signature("callback", spec["name"], cls, kwargs)
            callback = cls(**kwargs)
        if not isinstance(callback, Callback):
            raise ConfigError(f"callbacks.{key}: built a {type(callback).__name__}, not a Lightning Callback")
        if isinstance(callback, ProgressBar) and not cfg.trainer.get("enable_progress_bar", True):
            continue  # Lightning refuses a progress bar callback with enable_progress_bar=false
        callbacks.append(callback)
    return callbacks


def _build_loggers(cfg: DictConfig) -> list:
    return [
        hydra.utils.instantiate(spec, _convert_="all")
        for spec in (to_plain(cfg.get("logger")) or {}).values()
        if spec is not None
    ]


# FSDP: `trainer.strategy.auto_wrap_policy` / `activation_checkpointing_policy` name which module classes become
# FSDP units / are activation-checkpointed: `blocks`, the block classes each model declares (`fsdp_units`)
BLOCKS_POLICY = "blocks"
_FSDP_TARGET = "lightning.pytorch.strategies.FSDPStrategy"
_FSDP_POLICY_KEYS = ("auto_wrap_policy", "activation_checkpointing_policy")


def fsdp_block_set(key: str, value: Any, system) -> Optional[set]:
    """The module classes of ``trainer.strategy.<key>``: for ``blocks`` those the models of ``system`` declare;
    ``None`` for null, or when no model declares blocks (then the whole model is one FSDP unit / nothing is
    activation-checkpointed)."""
    if value is None:
        return None
    if value != BLOCKS_POLICY:
        raise ConfigError(f"trainer.strategy.{key}={value!r}: unknown policy; `{BLOCKS_POLICY}` (each block class "
                          "the models declare in `fsdp_units`, e.g. the DiT blocks) or null")
    classes = block_classes(system)
    if not classes:
        log.info("trainer.strategy.%s=%s: no model of this run declares blocks; the whole model is one unit", key, value)
    return classes or None


def _build_fsdp_strategy(cfg: DictConfig, strategy: dict, system):
    """Lightning's FSDP strategy with the block classes of :func:`fsdp_block_set`; when it checkpoints
    activations by block, the DiTs' own block checkpointing is switched off (not both)."""
    policies = {key: fsdp_block_set(key, strategy.pop(key, None), system) for key in _FSDP_POLICY_KEYS}
    if policies["activation_checkpointing_policy"]:
        for name, module in system.named_modules():
            if isinstance(module, FlowDiT):
                if module.memory_controller is not None:
                    raise ConfigError(
                        f"{name}: elastic block checkpointing (memory_controller) and FSDP activation "
                        "checkpointing exclude each other; set trainer.strategy.activation_checkpointing_policy=null"
                    )
                if module.checkpoint_blocks:
                    log.info("%s: FSDP checkpoints the DiT blocks; the model's checkpoint_blocks=%d is switched off",
                             name, module.checkpoint_blocks)
                    module.checkpoint_blocks = 0
    chosen = {k: v for k, v in policies.items() if v}
    if str(cfg.trainer.get("accelerator")) == "cpu":
        strategy.pop("_target_")
        return CPUFSDPStrategy(**strategy, **chosen)
    return hydra.utils.instantiate(strategy, **chosen, _convert_="all")


def _build_trainer(cfg: DictConfig, system, callbacks: list, loggers: list):
    """The Lightning trainer; ``trainer=fsdp`` gets its strategy from :func:`_build_fsdp_strategy`."""
    strategy = to_plain(cfg.trainer.get("strategy"))
    if not (isinstance(strategy, Mapping) and strategy.get("_target_") == _FSDP_TARGET):
        return hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False, _convert_="all")
    built = _build_fsdp_strategy(cfg, strategy, system)
    trainer_cfg = {k: v for k, v in to_plain(cfg.trainer).items() if k != "strategy"}
    return hydra.utils.instantiate(trainer_cfg, strategy=built, callbacks=callbacks, logger=loggers or False,
                                   _convert_="all")


def build(cfg: DictConfig) -> dict[str, Any]:
    """Validate ``cfg`` and build ``{"datamodule", "system", "callbacks", "loggers", "trainer"}``."""
    validate(cfg)
    cfg = resolve_backends(cfg)
    data, model, system = to_plain(cfg.data), to_plain(cfg.model), to_plain(cfg.system)
    dm_cls, dm_kwargs = _named_plugin("data", DATAMODULES, data, "data")
    sys_cls, sys_kwargs = _named_plugin("system", SYSTEMS, system, "system")
    datamodule = dm_cls(**dm_kwargs)
    lightning_module = sys_cls(model=model, **sys_kwargs)
    lightning_module.set_sparse_backend(cfg.sparse.backend, to_plain(cfg.sparse.per_model))
    callbacks = _build_callbacks(cfg)
    loggers = _build_loggers(cfg)
    trainer = _build_trainer(cfg, lightning_module, callbacks, loggers)
    return {
        "datamodule": datamodule,
        "system": lightning_module,
        "callbacks": callbacks,
        "loggers": loggers,
        "trainer": trainer,
    }

