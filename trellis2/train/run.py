"""A training run from a composed config: the run directory (the resolved config written next to the
checkpoints, rank 0 only), resume (``ckpt_path=auto``; with the default timestamped run directory the same
command finds the preempted run of the same task and config) or initial weights (``init_from``), the fit,
and the run summary (``summary.json`` and one line on the console). With ``finetune=lora`` the base weights come
from ``init_from`` on every launch (a resume too), the adapters are added before the fit (a target that matches
no layer: status 2), a resume on other base weights stops with status 2, and a finished run writes its adapter
files into ``<run dir>/adapters/``.

Exit status of :func:`run`: 0 finished; 2 bad configuration (the message names the key and, for an unknown
plugin, lists the known names); ``128 + signal`` when preempted by SIGTERM/SIGUSR1 after writing
``last.ckpt``; 1 any other failure (an exception).
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import shlex
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import lightning.pytorch as pl
import torch
from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.loggers import CSVLogger
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from trellis2.callbacks.preemption import TrainingPreempted
from trellis2.models.adapters import check_targets, export_adapters
from trellis2.models.finetune import FinetuneError
from trellis2.models.weights import EMA_STATE_KEY, read_checkpoint
from trellis2.train.checks import check_finetune_config
from trellis2.train.build import build, resolve_backends, validate
from trellis2.train.config import EXIT_CONFIG_ERROR, ConfigError, amp_device, finalize_config, open_struct, to_plain
from trellis2.train.launch_env import MultiProcessRunIdError, env_is_rank_zero
from trellis2.sparse.cpu import cpu_model, matmul_gflops

__all__ = ["config_hash", "find_preempted_run", "continue_csv_logs", "train", "summary_line", "run"]

log = logging.getLogger(__name__)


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
    if not HydraConfig.initialized():
        return None
    hydra_cfg = HydraConfig.get()
    if any(o.startswith("hydra.run.dir=") for o in hydra_cfg.overrides.hydra):
        return None
    if str(hydra_cfg.mode) != "RunMode.RUN":
        return None
    return Path(hydra_cfg.runtime.output_dir).parent


def continue_csv_logs(loggers: Sequence[Any]) -> None:
    """On resume, keep the rows of each CSV logger's ``metrics.csv`` (Lightning's writer clears an
    existing file when it starts): they are read, the writer is started, and they are written back
    first, so the resumed run's rows follow them in the same file."""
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
    if HydraConfig.initialized():
        hydra_cfg = HydraConfig.get()
        args = list(hydra_cfg.overrides.task) + [o for o in hydra_cfg.overrides.hydra if o.startswith("hydra.run.dir=")]
        return f"cd {shlex.quote(os.getcwd())} && " + " ".join(["python", "-m", "trellis2.train", *map(shlex.quote, args)])
    return f"python -m trellis2.train <the same overrides> hydra.run.dir={shlex.quote(str(output_dir))}"


def train(cfg: DictConfig) -> dict[str, Any]:
    """Train with a composed config; returns the run summary (also written to ``summary.json``)."""
    _route_lightning_logs()
    cfg = finalize_config(cfg)  # idempotent: a config from compose_config is already final
    validate(cfg)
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

    finetune = check_finetune_config(cfg)
    lora = finetune["mode"] == "lora"
    parts = build(cfg)
    system, trainer = parts["system"], parts["trainer"]
    if lora:  # before any weights load: a target that matches no layer stops the run here
        try:
            for name, (module, _) in system.exportable_modules().items():
                check_targets(module, finetune["targets"], f"`{name}`")
        except FinetuneError as exc:
            raise ConfigError(f"finetune: {exc}") from None
    init_report = None
    if finetune["mode"] != "none" and not cfg.get("init_from"):
        _console(f"finetune={finetune['mode']} without init_from: the base weights are the random initialisation"
                 + (" (its zero output layer gives the adapters no gradient)" if lora else ""))
    if cfg.get("init_from") and (resume_from is None or lora):  # LoRA: the frozen base comes from init_from
        init_report = system.load_initial_weights(to_plain(cfg.init_from), use_ema=bool(cfg.get("init_from_ema", True)))
        log.info("init_from %s:\n%s", to_plain(cfg.init_from), init_report.format())
        for message in init_report.warnings:
            _console(f"init_from: {message}")
        if rank_zero:
            _write_json(output_dir / "init_report.json", {"source": to_plain(cfg.init_from), **init_report.to_dict()})
    elif cfg.get("init_from"):
        log.info("resuming from %s: init_from ignored", resume_from)
    if lora:
        try:
            hashes = system.add_adapters(finetune, stage=str(cfg.system.name))
        except FinetuneError as exc:
            raise ConfigError(f"finetune: {exc}") from None
        trainable = sum(p.numel() for p in system.parameters() if p.requires_grad)
        _console(f"finetune=lora: rank {finetune['rank']} adapters on {', '.join(finetune['targets'])}, "
                 f"{trainable:,} trainable parameters; base weights {hashes}")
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
    if lora and status == "finished":
        summary["adapters"] = [str(p) for p in _write_adapters(trainer, checkpoint_dir, output_dir)]
    if preempted is not None:
        summary["exit_code"] = preempted.exit_code
        summary["preempted_by_signal"] = preempted.signum
        summary["resume_command"] = _resume_command(output_dir)
    if trainer.is_global_zero:
        _write_json(output_dir / "summary.json", summary)
    return summary


def _write_adapters(trainer, checkpoint_dir: Path, output_dir: Path) -> list[Path]:
    """``<run dir>/adapters/<module>/`` from the final state: ``last.ckpt`` when it is at the final step, else a
    ``final.ckpt`` saved now (all ranks); the EMA adapters where the run has them. Rank 0 writes."""
    last = checkpoint_dir / "last.ckpt"
    if last.exists() and int(read_checkpoint(last).get("global_step", -1)) == trainer.global_step:
        source = last
    else:
        source = checkpoint_dir / "final.ckpt"
        trainer.save_checkpoint(source)
    if not trainer.is_global_zero:
        return []
    return export_adapters(source, output_dir, use_ema=bool(read_checkpoint(source).get(EMA_STATE_KEY)))


def summary_line(summary: Mapping[str, Any], limit: int = 6, keys: Optional[Sequence[str]] = None) -> str:
    """One line: status, steps, the final metrics, the reconstruction picture, the run directory.

    ``keys``: the metrics to show, in order (an experiment's ``summary_metrics``); a key the
    evaluation before training also measured (``eval_at_start``) shows as ``before → after``. Default:
    the first ``limit`` train/loss and val metrics."""
    metrics = summary.get("metrics") or {}
    before = summary.get("eval_at_start") or {}
    if keys is None:
        keys = [k for k in sorted(metrics) if k.startswith(("train/loss", "val/"))][:limit]
    shown = " ".join(f"{k}={before[k]:.4g}→{metrics[k]:.4g}" if k in before else f"{k}={metrics[k]:.4g}"
                     for k in keys if k in metrics)
    steps = f"step {summary['global_step']}"
    if summary.get("max_steps", -1) > 0:
        steps += f"/{summary['max_steps']}"
    picture = f" | picture {summary['reconstruction_image']}" if summary.get("reconstruction_image") else ""
    return f"{summary['status']} at {steps}" + (f" | {shown}" if shown else "") + picture + f" | {summary['output_dir']}"


def run(cfg: DictConfig) -> int:
    """:func:`train` with errors turned into exit statuses (see the module docstring)."""
    try:
        summary = train(cfg)
    except (ConfigError, FinetuneError, MultiProcessRunIdError, OmegaConfBaseException) as exc:
        print(f"trellis2.train: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    if env_is_rank_zero():
        keys = to_plain(cfg.get("summary_metrics"))
        print(f"trellis2.train: {summary_line(summary, keys=keys)}", file=sys.stderr, flush=True)
    if summary["status"] == "preempted":
        print(
            f"trellis2.train: preempted at step {summary['global_step']} (checkpoint {summary['last_checkpoint']}); "
            f"to resume run: {summary['resume_command']}",
            file=sys.stderr,
        )
        return int(summary["exit_code"])
    return 0
