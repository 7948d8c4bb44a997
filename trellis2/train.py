"""``python -m trellis2.train +experiment=NAME [overrides...]``: the training entry point.

Composes the Hydra config (``conf/``, shipped inside the package as ``trellis2/conf``; the debug
presets are part of the composition, so the command line wins over them and ``--cfg job`` shows what
runs), checks the whole configuration before any work (keys, plugin names, backends, data paths,
weights files), seeds, builds the data module, system, callbacks, loggers and Lightning trainer, writes
the resolved config next to the checkpoints (rank 0 only), resumes (``ckpt_path=auto``; with the
default timestamped run directory the same command finds the preempted run of the same task and
config) or initialises weights (``init_from``), trains, and prints one summary line.

Exit status: 0 finished; 2 bad configuration (the message names the key and, for an unknown plugin,
lists the known names); ``128 + signal`` when preempted by SIGTERM/SIGUSR1 after writing
``last.ckpt``; 1 any other failure.
"""

from __future__ import annotations

import sys

from trellis2.config import (
    CONFIG_DIR,
    CONFIG_NAME,
    EXIT_CONFIG_ERROR,
    HYDRA_FLAGS_WITHOUT_RUN,
    ConfigError,
    amp_device,
    check_top_level_keys,
    compose_config,
    finalize_config,
    normalize_overrides,
    open_struct,
    precheck,
)


def exit_on_config_error(argv: Sequence[str]) -> list[str]:
    """The command line's overrides, normalised; exit with status 2 when they do not compose."""
    argv = normalize_overrides(argv)
    if not any(flag in argv for flag in HYDRA_FLAGS_WITHOUT_RUN):
        error = precheck(argv)
        if error is not None:
            print(f"trellis2.train: configuration error: {error}", file=sys.stderr)
            sys.exit(EXIT_CONFIG_ERROR)
    return argv


if __name__ == "__main__":
    # `python -m trellis2.train`: a command line that does not compose (a typo, an unknown key) stops here,
    # before torch, Lightning and the plugins load, in about two seconds rather than ten.
    sys.argv[1:] = exit_on_config_error(sys.argv[1:])

# The training stack: loaded after the check above (hence not at the very top of the file).

import csv  # noqa: E402
import difflib  # noqa: E402
import hashlib  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import os  # noqa: E402
import shlex  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Mapping, Optional, Sequence  # noqa: E402

import hydra  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, ListConfig, OmegaConf  # noqa: E402
from omegaconf.errors import OmegaConfBaseException  # noqa: E402

from trellis2.models.dit import DiTBlock, FlowDiT  # noqa: E402
from trellis2.registry import (  # noqa: E402
    ATTENTION_BACKENDS,
    CALLBACKS,
    DATAMODULES,
    MODELS,
    SPARSE_CONV_BACKENDS,
    SYSTEMS,
    UnknownPluginError,
)
from trellis2.render.losses import _candidate_paths as lpips_weight_paths  # noqa: E402
from trellis2.sparse.backends import DEFAULT_BACKEND as DEFAULT_SPARSE_BACKEND  # noqa: E402
from trellis2.sparse.backends import ENV_VAR as SPARSE_BACKEND_ENV_VAR  # noqa: E402
from trellis2.sparse.cpu import cpu_model, matmul_gflops  # noqa: E402
from trellis2.utils.fsdp import full_optimizer_state  # noqa: E402
from trellis2.utils.launch_env import MultiProcessRunIdError, env_is_rank_zero  # noqa: E402
from trellis2.callbacks.preemption import TrainingPreempted  # noqa: E402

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

# Lightning's own objects may be built from `_target_`; everything of trellis2 goes through a registry.
_TARGET_PREFIXES = ("lightning.", "pytorch_lightning.", "torch.")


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
    if not isinstance(render, Mapping) or not render.get("lpips") or not render.get("lpips_pretrained"):
        return
    tried = lpips_weight_paths(render.get("lpips_path"))
    if not any(path.is_file() for path in tried):
        raise ConfigError(
            "system.render.lpips_pretrained=true: the LPIPS loss needs the VGG16 trunk weights "
            f"({tried[-1].name}), not found at: {', '.join(str(p) for p in tried)}. Put the file at one of "
            "these paths or set system.render.lpips_path=FILE; for a smoke run without them set "
            "system.render.lpips_pretrained=false (random trunk)"
        )


def resolve_backends(cfg: DictConfig) -> DictConfig:
    """Check ``sparse.backend`` / ``attention.backend`` (and their per-model entries) against the
    registries and write the names the run uses into the config (so ``config.yaml`` records them).

    ``sparse.backend: null`` falls back to the environment variable ``TRELLIS2_SPARSE_BACKEND``, then to
    ``torch``; ``attention.backend: null`` leaves every model its own default.
    """
    cfg = cfg.copy()
    sparse = cfg.get("sparse") or {}
    attention = cfg.get("attention") or {}
    model_parts = {key.split(".")[1] if key.count(".") == 2 else "model" for key, _ in _model_names(_plain(cfg.model) or {})}
    checks = [("sparse", SPARSE_CONV_BACKENDS, sparse), ("attention", ATTENTION_BACKENDS, attention)]
    resolved: dict[str, Any] = {}
    for group, registry, node in checks:
        default = node.get("backend")
        if group == "sparse" and default is None:
            default = os.environ.get(SPARSE_BACKEND_ENV_VAR) or DEFAULT_SPARSE_BACKEND
        per_model = dict(_plain(node.get("per_model")) or {})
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


def _validate(cfg: DictConfig) -> None:
    check_top_level_keys(cfg)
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
            _check_lightning_kwargs(f"callbacks.{key}", spec)
        else:
            cls, kwargs = _named_plugin("callback", CALLBACKS, spec, f"callbacks.{key}")
            _check_signature("callback", spec["name"], cls, kwargs)
    for key, spec in (_plain(cfg.get("logger")) or {}).items():
        if spec is not None:
            _check_target(f"logger.{key}", spec)
            _check_lightning_kwargs(f"logger.{key}", spec)
    trainer = _plain(cfg.trainer)
    _check_target("trainer", trainer)
    _check_lightning_kwargs("trainer", trainer, extra=("callbacks", "logger"))
    callbacks = _plain(cfg.get("callbacks")) or {}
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


def _build_callbacks(cfg: DictConfig) -> list:
    from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ProgressBar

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
        if isinstance(callback, ProgressBar) and not cfg.trainer.get("enable_progress_bar", True):
            continue  # Lightning refuses a progress bar callback with enable_progress_bar=false
        callbacks.append(callback)
    return callbacks


def continue_csv_logs(loggers: Sequence[Any]) -> None:
    """On resume, keep the rows of each CSV logger's ``metrics.csv`` (Lightning's writer clears an
    existing file when it starts): they are read, the writer is started, and they are written back
    first, so the resumed run's rows follow them in the same file."""
    from lightning.pytorch.loggers import CSVLogger

    if not env_is_rank_zero():
        return
    for logger in loggers:
        if not isinstance(logger, CSVLogger):
            continue
        path = Path(logger.log_dir) / "metrics.csv"
        if not path.is_file():
            continue
        with open(path, newline="") as f:
            rows = [{k: v for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]
        writer = logger.experiment  # starting the writer removes the old file
        writer.metrics = rows + list(writer.metrics)
        writer.save()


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
    from lightning.pytorch.core.optimizer import LightningOptimizer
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

        def optimizer_state(self, optimizer) -> dict:
            """A full checkpoint's optimizer state gathered so that it survives on a CPU
            (``trellis2.utils.fsdp.full_optimizer_state``; Lightning's own gather returns, on a CPU,
            ``exp_avg`` overwritten by ``exp_avg_sq``, and a resumed run's steps then differ)."""
            if self._state_dict_type != "full":
                return super().optimizer_state(optimizer)
            if isinstance(optimizer, LightningOptimizer):
                optimizer = optimizer._optimizer
            return full_optimizer_state(self.model, optimizer, self.global_rank)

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
    cfg = resolve_backends(cfg)
    data, model, system = _plain(cfg.data), _plain(cfg.model), _plain(cfg.system)
    dm_cls, dm_kwargs = _named_plugin("data", DATAMODULES, data, "data")
    sys_cls, sys_kwargs = _named_plugin("system", SYSTEMS, system, "system")
    datamodule = dm_cls(**dm_kwargs)
    lightning_module = sys_cls(model=model, **sys_kwargs)
    lightning_module.set_sparse_backend(cfg.sparse.backend, _plain(cfg.sparse.per_model))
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


RUN_PLACEHOLDER = "<run dir>"


def config_hash(cfg: DictConfig) -> str:
    """A hash of the resolved config with the run directory left out: the same command (same task,
    same values) hashes the same in any run directory."""
    cfg = cfg.copy()
    with open_struct(cfg):
        cfg.paths.output_dir = RUN_PLACEHOLDER
        cfg.pop("hydra", None)
        cfg.pop("ckpt_path", None)
    text = json.dumps(OmegaConf.to_container(cfg, resolve=True), sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def find_preempted_run(runs_root: Path, digest: str, exclude: Optional[Path] = None) -> Optional[Path]:
    """The newest run directory under ``runs_root`` whose ``summary.json`` says it was preempted with a
    config of hash ``digest`` (a finished or failed run is never picked)."""
    candidates = []
    for summary_file in runs_root.glob("*/summary.json"):
        run_dir = summary_file.parent
        if exclude is not None and run_dir.resolve() == exclude.resolve():
            continue
        try:
            summary = json.loads(summary_file.read_text())
        except (OSError, ValueError):
            continue
        if summary.get("status") == "preempted" and summary.get("config_hash") == digest:
            if (run_dir / "checkpoints" / "last.ckpt").exists():
                candidates.append((summary_file.stat().st_mtime, run_dir))
    return max(candidates)[1] if candidates else None


def _hydra_run_dir_is_default() -> Optional[Path]:
    """Under ``python -m trellis2.train`` with the default (timestamped) run directory: the folder that
    holds the task's runs; ``None`` when the run directory was chosen (``hydra.run.dir=...``) or outside
    Hydra."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    hydra_cfg = HydraConfig.get()
    if any(o.startswith("hydra.run.dir=") for o in hydra_cfg.overrides.hydra):
        return None
    if str(hydra_cfg.mode) != "RunMode.RUN":
        return None
    return Path(hydra_cfg.runtime.output_dir).parent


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


def _console(message: str) -> None:
    """A line for the person at the terminal (stderr, rank 0 only), also in the run's log."""
    log.info(message)
    if env_is_rank_zero():
        print(f"trellis2.train: {message}", file=sys.stderr, flush=True)


def _announce_debug_data(cfg: DictConfig) -> None:
    preset, data = cfg.get("debug_preset"), cfg.get("data")
    if not preset or data is None or not data.get("synthetic"):
        return
    synthetic = data.synthetic
    _console(
        f"debug={preset}: training on {synthetic.get('num', '?')} synthetic assets at "
        f"{data.get('resolution', '?')}³ in {data.get('path')} (made on first use), not the experiment's "
        "data; pass data.path=... data.synthetic=null to use yours"
    )


BF16_PRECISIONS = ("bf16-mixed", "bf16-true", "bf16")


def _warn_slow_bf16(cfg: DictConfig) -> Optional[str]:
    """On a CPU run with a bf16 preset, measure bf16 and fp32 matrix products and warn when bf16 is much
    slower (CPUs without native bf16 arithmetic emulate it)."""
    trainer = cfg.trainer
    if str(trainer.get("precision")) not in BF16_PRECISIONS or amp_device(trainer.get("accelerator", "auto")) != "cpu":
        return None
    fp32, bf16 = matmul_gflops(torch.float32), matmul_gflops(torch.bfloat16)
    if bf16 >= 0.5 * fp32:
        return None
    message = (
        f"trainer.precision={trainer.precision} on {cpu_model()}: bf16 matrix products run at {bf16:.2f} GFLOP/s "
        f"against {fp32:.2f} GFLOP/s in fp32 ({fp32 / max(bf16, 1e-9):.1f}× slower); this CPU has no fast bf16. "
        "Use trainer/precision=fp32 on it"
    )
    warnings.warn(message, RuntimeWarning, stacklevel=2)
    _console(message)
    return message


def _resume_command(output_dir: Path) -> str:
    """The command that continues this run. Under ``python -m trellis2.train`` it is the same command:
    with the default run directory the rerun finds this run by task name and config hash; with
    ``hydra.run.dir=...`` it lands in the same directory. Outside Hydra (a config composed in Python)
    the run directory must be given."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        hydra_cfg = HydraConfig.get()
        args = list(hydra_cfg.overrides.task) + [o for o in hydra_cfg.overrides.hydra if o.startswith("hydra.run.dir=")]
        return f"cd {shlex.quote(os.getcwd())} && " + " ".join(["python", "-m", "trellis2.train", *map(shlex.quote, args)])
    return f"python -m trellis2.train <the same overrides> hydra.run.dir={shlex.quote(str(output_dir))}"


def train(cfg: DictConfig) -> dict[str, Any]:
    """Train with a composed config; returns the run summary (also written to ``summary.json``)."""
    import lightning.pytorch as pl

    _route_lightning_logs()
    cfg = finalize_config(cfg)  # idempotent: a config from compose_config is already final
    _validate(cfg)
    cfg = resolve_backends(cfg)
    digest = config_hash(cfg)
    runs_root = _hydra_run_dir_is_default()
    if runs_root is not None and cfg.get("ckpt_path") == "auto":
        previous = find_preempted_run(runs_root, digest, exclude=Path(cfg.paths.output_dir))
        if previous is not None:
            with open_struct(cfg):
                cfg.paths.output_dir = str(previous)
            _console(f"resuming the preempted run {previous} (same task and config, hash {digest})")
    _announce_debug_data(cfg)
    bf16_warning = _warn_slow_bf16(cfg)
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
        for message in init_report.warnings:
            _console(f"init_from: {message}")
        if rank_zero:
            _write_json(output_dir / "init_report.json", {"source": _plain(cfg.init_from), **init_report.to_dict()})
    elif cfg.get("init_from"):
        log.info("resuming from %s: init_from ignored", resume_from)
    if resume_from:
        log.info("resuming from %s", resume_from)
        continue_csv_logs(parts["loggers"])

    status, preempted = "finished", None
    try:
        trainer.fit(system, datamodule=parts["datamodule"], ckpt_path=resume_from)
    except TrainingPreempted as exc:
        status, preempted = "preempted", exc

    summary: dict[str, Any] = {
        "status": status,
        "global_step": int(trainer.global_step),
        "max_steps": int(trainer.max_steps),
        "world_size": int(trainer.world_size),
        "output_dir": str(output_dir),
        "config_hash": digest,
        "resumed_from": resume_from,
        "last_checkpoint": str(checkpoint_dir / "last.ckpt") if (checkpoint_dir / "last.ckpt").exists() else None,
        "metrics": _metrics(trainer),
        "init_report": init_report.to_dict() if init_report is not None else None,
        "warnings": [bf16_warning] if bf16_warning else [],
    }
    for callback in parts["callbacks"]:
        if hasattr(callback, "summary"):
            summary.update(callback.summary())
    if preempted is not None:
        summary["exit_code"] = preempted.exit_code
        summary["preempted_by_signal"] = preempted.signum
        summary["resume_command"] = _resume_command(output_dir)
    if trainer.is_global_zero:
        _write_json(output_dir / "summary.json", summary)
    return summary


def summary_line(summary: Mapping[str, Any], limit: int = 6) -> str:
    """One line: status, steps, the final train/val metrics, the run directory."""
    metrics = summary.get("metrics") or {}
    keys = [k for k in sorted(metrics) if k.startswith(("train/loss", "val/"))][:limit]
    shown = " ".join(f"{k}={metrics[k]:.4g}" for k in keys)
    steps = f"step {summary['global_step']}"
    if summary.get("max_steps", -1) > 0:
        steps += f"/{summary['max_steps']}"
    return f"{summary['status']} at {steps}" + (f" | {shown}" if shown else "") + f" | {summary['output_dir']}"


def run(cfg: DictConfig) -> int:
    """:func:`train` with errors turned into exit statuses (see the module docstring)."""
    try:
        summary = train(cfg)
    except (ConfigError, MultiProcessRunIdError, OmegaConfBaseException) as exc:
        print(f"trellis2.train: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    if env_is_rank_zero():
        print(f"trellis2.train: {summary_line(summary)}", file=sys.stderr, flush=True)
    if summary["status"] == "preempted":
        print(
            f"trellis2.train: preempted at step {summary['global_step']} (checkpoint {summary['last_checkpoint']}); "
            f"to resume run: {summary['resume_command']}",
            file=sys.stderr,
        )
        return int(summary["exit_code"])
    return 0


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name=CONFIG_NAME)
def _hydra_main(cfg: DictConfig) -> None:
    code = run(cfg)
    if code:
        sys.exit(code)


def main(argv: Optional[Sequence[str]] = None) -> None:
    sys.argv[1:] = exit_on_config_error(sys.argv[1:] if argv is None else argv)
    _hydra_main()


if __name__ == "__main__":
    _hydra_main()  # the command line was checked at the top of the file
