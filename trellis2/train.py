"""``python -m trellis2.train +experiment=NAME [overrides...]``: the training entry point.

Composes the Hydra config (``conf/``, shipped inside the package as ``trellis2/conf``), applies the
debug preset, checks every plugin name before anything is built, seeds, builds the data module,
system, callbacks, loggers and Lightning trainer, writes the resolved config next to the checkpoints
(rank 0 only), resumes (``ckpt_path=auto``) or initialises weights (``init_from``), and trains.

Exit status: 0 finished; 2 bad configuration (the message names the key and, for an unknown plugin,
lists the known names); ``128 + signal`` when preempted by SIGTERM/SIGUSR1 after writing
``last.ckpt``; 1 any other failure.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import hydra
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from trellis2.models.dit import DiTBlock, FlowDiT
from trellis2.registry import CALLBACKS, DATAMODULES, MODELS, SYSTEMS, UnknownPluginError
from trellis2.utils.launch_env import (
    MultiProcessRunIdError,
    env_devices_per_node,
    env_is_rank_zero,
    env_num_nodes,
    env_run_id,
)

__all__ = [
    "CONFIG_DIR",
    "ConfigError",
    "compose_config",
    "finalize_config",
    "build",
    "train",
    "main",
]

log = logging.getLogger("trellis2.train")

CONFIG_DIR = Path(__file__).resolve().parent / "conf"
CONFIG_NAME = "train"
EXIT_CONFIG_ERROR = 2
# Lightning's own objects may be built from `_target_`; everything of trellis2 goes through a registry.
_TARGET_PREFIXES = ("lightning.", "pytorch_lightning.", "torch.")


class ConfigError(ValueError):
    """The configuration is unusable; the message says which key and why."""


# --- OmegaConf resolvers used by conf/ (registered on import, before Hydra composes) ----------------
def _amp_device(accelerator: Any = "auto") -> str:
    accelerator = str(accelerator)
    if accelerator in ("gpu", "cuda"):
        return "cuda"
    if accelerator == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return "cpu"


def _stable_id(path: Any) -> str:
    return hashlib.sha1(str(Path(str(path)).resolve()).encode()).hexdigest()[:16]


_process_run_id: Optional[str] = None


def _run_id() -> str:
    """The run id of this process, computed once: Hydra re-resolves ``hydra.run.dir`` on every access
    (Lightning's launcher reads it after it set WORLD_SIZE for its children), and a timestamp must not
    change between accesses."""
    global _process_run_id
    if _process_run_id is None:
        _process_run_id = env_run_id()
    return _process_run_id


_RESOLVERS = {
    "trellis2.run_id": _run_id,
    "trellis2.rank_zero": lambda value: value if env_is_rank_zero() else None,
    "trellis2.rank_zero_path": lambda path: path if env_is_rank_zero() else os.devnull,
    "trellis2.num_nodes": lambda: env_num_nodes(),
    "trellis2.devices_per_node": lambda default="auto": env_devices_per_node(default=default),
    "trellis2.amp_device": _amp_device,
    "trellis2.stable_id": _stable_id,
}
for _name, _fn in _RESOLVERS.items():
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)


# --- composition ---------------------------------------------------------------------------------
def compose_config(
    overrides: Sequence[str] = (),
    *,
    output_dir: Optional[str | Path] = None,
    config_dir: Optional[str | Path] = None,
) -> DictConfig:
    """Compose ``train.yaml`` with ``overrides`` outside a Hydra run (tests, notebooks, tools).

    ``paths.output_dir`` normally comes from Hydra's run directory; pass ``output_dir`` here instead.
    The debug preset is applied (:func:`finalize_config`).
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    overrides = list(overrides)
    if output_dir is not None:
        overrides.append(f"paths.output_dir={Path(output_dir).resolve()}")
    directory = Path(config_dir or CONFIG_DIR).resolve()
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(directory), version_base="1.3", job_name="trellis2_train"):
        cfg = compose(config_name=CONFIG_NAME, overrides=overrides)
    return finalize_config(cfg)


def finalize_config(cfg: DictConfig) -> DictConfig:
    """Apply the debug preset (``cfg.debug``) and the experiment's ``debug_overrides.<preset>``.

    Idempotent: the applied preset's name is kept in ``debug_applied``.
    """
    cfg = cfg.copy()
    preset = cfg.get("debug")
    overrides_by_preset = cfg.get("debug_overrides") or {}
    with _open_struct(cfg):
        cfg.pop("debug", None)
        cfg.pop("debug_overrides", None)
        if preset:
            preset = OmegaConf.to_container(preset, resolve=False)
            name = preset.pop("name", None)
            # tune only the callbacks/loggers the run has: a patch must not revive a disabled one
            for group in ("callbacks", "logger"):
                present = cfg.get(group) or {}
                if isinstance(preset.get(group), dict):
                    preset[group] = {k: v for k, v in preset[group].items() if present.get(k) is not None}
            cfg = OmegaConf.merge(cfg, preset)
            extra = overrides_by_preset.get(name) if name else None
            if extra:
                cfg = OmegaConf.merge(cfg, extra)
            cfg.debug_applied = name
    return cfg


class _open_struct:
    def __init__(self, cfg: DictConfig):
        self.cfg, self.was_struct = cfg, OmegaConf.is_struct(cfg)

    def __enter__(self):
        OmegaConf.set_struct(self.cfg, False)

    def __exit__(self, *exc):
        OmegaConf.set_struct(self.cfg, self.was_struct)


# --- validation and construction -----------------------------------------------------------------
def _plain(node: Any) -> Any:
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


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


def _validate(cfg: DictConfig) -> None:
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
    data, model, system = _plain(cfg.data), _plain(cfg.model), _plain(cfg.system)
    _named_plugin("data", DATAMODULES, data, "data")
    _named_plugin("system", SYSTEMS, system, "system")
    names = _model_names(model)
    if not names:
        raise ConfigError("model: needs `name` (a MODELS name) or sub-configs with `name` (e.g. encoder/decoder)")
    for key, name in names:
        if name not in MODELS:
            raise ConfigError(f"{key}: unknown model {name!r}; known model names: {', '.join(MODELS.names())}")
    for key, spec in (_plain(cfg.get("callbacks")) or {}).items():
        if spec is None:
            continue
        if "_target_" in spec:
            _check_target(f"callbacks.{key}", spec)
        else:
            _named_plugin("callback", CALLBACKS, spec, f"callbacks.{key}")
    for key, spec in (_plain(cfg.get("logger")) or {}).items():
        if spec is not None:
            _check_target(f"logger.{key}", spec)
    trainer = _plain(cfg.trainer)
    _check_target("trainer", trainer)
    callbacks = _plain(cfg.get("callbacks")) or {}
    adaptive = any(spec and spec.get("name") == "adaptive_grad_clip" for spec in callbacks.values())
    if adaptive and trainer.get("gradient_clip_val"):
        raise ConfigError(
            "trainer.gradient_clip_val and the adaptive_grad_clip callback would clip twice; "
            "set trainer.gradient_clip_val=null or callbacks.grad_clip=null"
        )


def _build_callbacks(cfg: DictConfig) -> list:
    from lightning.pytorch.callbacks import Callback, LearningRateMonitor

    has_logger = any(spec is not None for spec in (_plain(cfg.get("logger")) or {}).values())
    callbacks = []
    for key, spec in (_plain(cfg.get("callbacks")) or {}).items():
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
        callbacks.append(callback)
    return callbacks


def _build_loggers(cfg: DictConfig) -> list:
    return [
        hydra.utils.instantiate(spec, _convert_="all")
        for spec in (_plain(cfg.get("logger")) or {}).values()
        if spec is not None
    ]


# FSDP: config names of the module classes that become FSDP units / are activation-checkpointed
FSDP_BLOCKS = {"dit_block": DiTBlock}
_FSDP_TARGET = "lightning.pytorch.strategies.FSDPStrategy"
_FSDP_POLICY_KEYS = ("auto_wrap_policy", "activation_checkpointing_policy")


def _fsdp_strategy_class():
    from lightning.pytorch.strategies import FSDPStrategy

    class CPUFSDPStrategy(FSDPStrategy):
        """Lightning's FSDPStrategy on CPU processes over gloo (the CPU tests). Lightning refuses its own
        class (an exact type check) with any accelerator but CUDA, and wraps with ``device_id=None``,
        which torch's FSDP refuses on a machine without an accelerator; here the CPU is named as the
        FSDP device, the rest is Lightning's (the already-wrapped path: activation checkpointing)."""

        def _setup_model(self, model: torch.nn.Module) -> torch.nn.Module:
            from torch.distributed.fsdp import FullyShardedDataParallel

            if not any(isinstance(m, FullyShardedDataParallel) for m in model.modules()):
                model = FullyShardedDataParallel(
                    module=model,
                    cpu_offload=self.cpu_offload,
                    mixed_precision=self.mixed_precision_config,
                    sharding_strategy=self.sharding_strategy,
                    device_id=torch.device("cpu"),
                    **self.kwargs,
                )
                self.kwargs.pop("auto_wrap_policy", None)  # applied
            return super()._setup_model(model)

    return CPUFSDPStrategy


def _fsdp_block_set(key: str, value: Any) -> Optional[set]:
    if value is None:
        return None
    names = [value] if isinstance(value, str) else list(value)
    unknown = [n for n in names if n not in FSDP_BLOCKS]
    if unknown:
        raise ConfigError(f"trainer.strategy.{key}: unknown block {unknown}; known: {', '.join(FSDP_BLOCKS)} (or null)")
    return {FSDP_BLOCKS[n] for n in names}


def _build_trainer(cfg: DictConfig, system, callbacks: list, loggers: list):
    """The Lightning trainer; an FSDP strategy gets its block classes (``FSDP_BLOCKS``) and, when it
    checkpoints activations by block, the DiTs' own block checkpointing is switched off (not both)."""
    strategy = _plain(cfg.trainer.get("strategy"))
    if not (isinstance(strategy, Mapping) and strategy.get("_target_") == _FSDP_TARGET):
        return hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False, _convert_="all")
    policies = {key: _fsdp_block_set(key, strategy.pop(key, None)) for key in _FSDP_POLICY_KEYS}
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
    if str(cfg.trainer.get("accelerator")) == "cpu":
        strategy.pop("_target_")
        built = _fsdp_strategy_class()(**strategy, **{k: v for k, v in policies.items() if v})
    else:
        built = hydra.utils.instantiate(strategy, **{k: v for k, v in policies.items() if v}, _convert_="all")
    trainer_cfg = {k: v for k, v in _plain(cfg.trainer).items() if k != "strategy"}
    return hydra.utils.instantiate(trainer_cfg, strategy=built, callbacks=callbacks, logger=loggers or False,
                                   _convert_="all")


def build(cfg: DictConfig) -> dict[str, Any]:
    """Validate ``cfg`` and build ``{"datamodule", "system", "callbacks", "loggers", "trainer"}``."""
    _validate(cfg)
    data, model, system = _plain(cfg.data), _plain(cfg.model), _plain(cfg.system)
    dm_cls, dm_kwargs = _named_plugin("data", DATAMODULES, data, "data")
    _check_signature("data module", data["name"], dm_cls, dm_kwargs)
    sys_cls, sys_kwargs = _named_plugin("system", SYSTEMS, system, "system")
    _check_signature("system", system["name"], sys_cls, {"model": model, **sys_kwargs})
    datamodule = dm_cls(**dm_kwargs)
    lightning_module = sys_cls(model=model, **sys_kwargs)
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


# --- training ------------------------------------------------------------------------------------
def _resume_path(cfg: DictConfig, checkpoint_dir: Path) -> Optional[str]:
    value = cfg.get("ckpt_path")
    last = checkpoint_dir / "last.ckpt"
    if value in (None, False, "none", "null", ""):
        if last.exists():
            log.warning("ckpt_path=null: starting fresh although %s exists (it will be overwritten)", last)
        return None
    if value == "auto":
        return str(last) if last.exists() else None
    path = Path(str(value))
    if not path.exists():  # a file, or a sharded FSDP checkpoint directory
        raise ConfigError(f"ckpt_path: {path} does not exist")
    return str(path)


def _write_json(path: Path, payload: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, sort_keys=True, default=str) + "\n")


def _metrics(trainer) -> dict[str, float]:
    out = {}
    for key, value in trainer.callback_metrics.items():
        try:
            out[key] = float(value)
        except (TypeError, ValueError):
            continue
    return out


def _route_lightning_logs() -> None:
    """Lightning installs its own console handler when imported before logging is configured; under
    Hydra (root handlers present) route its records through the root logger instead, once."""
    if not logging.getLogger().hasHandlers():
        return
    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logger = logging.getLogger(name)
        for handler in list(logger.handlers):
            if type(handler) is logging.StreamHandler:
                logger.removeHandler(handler)
        logger.propagate = True


def train(cfg: DictConfig) -> dict[str, Any]:
    """Train with a composed config; returns the run summary (also written to ``summary.json``)."""
    import lightning.pytorch as pl

    from trellis2.callbacks.preemption import TrainingPreempted

    _route_lightning_logs()
    cfg = finalize_config(cfg)  # idempotent: a config from compose_config is already final
    _validate(cfg)
    if cfg.get("float32_matmul_precision"):
        torch.set_float32_matmul_precision(cfg.float32_matmul_precision)
    pl.seed_everything(int(cfg.seed), workers=True, verbose=False)

    rank_zero = env_is_rank_zero()
    output_dir = Path(cfg.paths.output_dir)
    checkpoint_dir = Path(cfg.paths.checkpoint_dir)
    resume_from = _resume_path(cfg, checkpoint_dir)
    if rank_zero:
        output_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, output_dir / "config.yaml", resolve=True)
        if cfg.get("print_config"):
            print(OmegaConf.to_yaml(cfg, resolve=True))

    parts = build(cfg)
    system, trainer = parts["system"], parts["trainer"]
    init_report = None
    if cfg.get("init_from") and resume_from is None:
        init_report = system.load_initial_weights(_plain(cfg.init_from), use_ema=bool(cfg.get("init_from_ema", True)))
        log.info("init_from %s:\n%s", _plain(cfg.init_from), init_report.format())
        if rank_zero:
            _write_json(output_dir / "init_report.json", {"source": _plain(cfg.init_from), **init_report.to_dict()})
    elif cfg.get("init_from"):
        log.info("resuming from %s: init_from ignored", resume_from)
    if resume_from:
        log.info("resuming from %s", resume_from)

    status, preempted = "finished", None
    try:
        trainer.fit(system, datamodule=parts["datamodule"], ckpt_path=resume_from)
    except TrainingPreempted as exc:
        status, preempted = "preempted", exc

    summary: dict[str, Any] = {
        "status": status,
        "global_step": int(trainer.global_step),
        "world_size": int(trainer.world_size),
        "output_dir": str(output_dir),
        "resumed_from": resume_from,
        "last_checkpoint": str(checkpoint_dir / "last.ckpt") if (checkpoint_dir / "last.ckpt").exists() else None,
        "metrics": _metrics(trainer),
        "init_report": init_report.to_dict() if init_report is not None else None,
    }
    for callback in parts["callbacks"]:
        if hasattr(callback, "summary"):
            summary.update(callback.summary())
    if preempted is not None:
        summary["exit_code"] = preempted.exit_code
        summary["preempted_by_signal"] = preempted.signum
    if trainer.is_global_zero:
        _write_json(output_dir / "summary.json", summary)
    return summary


def run(cfg: DictConfig) -> int:
    """:func:`train` with errors turned into exit statuses (see the module docstring)."""
    try:
        summary = train(cfg)
    except (ConfigError, MultiProcessRunIdError, OmegaConfBaseException) as exc:
        print(f"trellis2.train: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    if summary["status"] == "preempted":
        print(
            f"trellis2.train: preempted at step {summary['global_step']}; rerun the same command to resume "
            f"from {summary['last_checkpoint']}",
            file=sys.stderr,
        )
        return int(summary["exit_code"])
    return 0


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name=CONFIG_NAME)
def _hydra_main(cfg: DictConfig) -> None:
    code = run(cfg)
    if code:
        sys.exit(code)


def main() -> None:
    _hydra_main()


if __name__ == "__main__":
    main()
