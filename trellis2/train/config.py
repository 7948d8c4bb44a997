"""The training configuration: composing ``conf/`` (shipped as ``trellis2/conf``) and the OmegaConf
resolvers it uses.

Light on purpose (Hydra and OmegaConf only, no torch, no Lightning, no plugins): ``python -m
trellis2.train`` composes the command line once before the training stack loads
(:mod:`trellis2.train.checks`), so a misspelled or unknown key stops with status 2 in about a second.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any, Optional, Sequence

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from trellis2.train.launch_env import env_devices_per_node, env_is_rank_zero, env_num_nodes, env_run_id
from trellis2.models.presets import preset_kwargs

__all__ = [
    "CONFIG_DIR",
    "CONFIG_NAME",
    "EXIT_CONFIG_ERROR",
    "ConfigError",
    "compose_config",
    "finalize_config",
    "amp_device",
    "normalize_overrides",
    "open_struct",
    "to_plain",
]

log = logging.getLogger("trellis2.train")

CONFIG_DIR = Path(__file__).resolve().parent.parent / "conf"
CONFIG_NAME = "train"
EXIT_CONFIG_ERROR = 2


class ConfigError(ValueError):
    """The configuration is unusable; the message says which key and why."""


# --- OmegaConf resolvers used by conf/ (registered on import, before Hydra composes) ----------------
def amp_device(accelerator: Any = "auto") -> str:
    accelerator = str(accelerator)
    if accelerator in ("gpu", "cuda"):
        return "cuda"
    if accelerator == "auto":
        import torch  # only when a config asks: composing a config must not load torch (fast config errors)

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


def latest_checkpoint(runs: Any, experiment: Any) -> str:
    """``last.ckpt`` of the newest finished run under ``runs`` (``<runs>/<run id>/summary.json`` with
    status ``finished``): where a follow-up experiment starts (``init_from``). None there is a
    configuration error naming the command that makes one."""
    root = Path(str(runs))
    found = []
    for summary_file in root.glob("*/summary.json"):
        try:
            status = json.loads(summary_file.read_text()).get("status")
        except (OSError, ValueError):
            continue
        checkpoint = summary_file.parent / "checkpoints" / "last.ckpt"
        if status == "finished" and checkpoint.exists():
            found.append((summary_file.stat().st_mtime, str(checkpoint)))
    if not found:
        raise ConfigError(
            f"init_from: no finished `{experiment}` run under {root}; run `python -m trellis2.train "
            f"+experiment={experiment}` first (with the same paths.log_dir), or pass init_from=PATH"
        )
    return max(found)[1]


_RESOLVERS = {
    "trellis2.run_id": _run_id,
    "trellis2.rank_zero": lambda value: value if env_is_rank_zero() else None,
    "trellis2.rank_zero_path": lambda path: path if env_is_rank_zero() else os.devnull,
    "trellis2.num_nodes": lambda: env_num_nodes(),
    "trellis2.devices_per_node": lambda default="auto": env_devices_per_node(default=default),
    "trellis2.amp_device": amp_device,
    "trellis2.stable_id": _stable_id,
    "trellis2.latest_checkpoint": latest_checkpoint,
    # one value of a model preset file (conf/model_preset/<name>/<preset>.yaml), e.g. for a debug setup
    "trellis2.model_preset": lambda name, preset, key: preset_kwargs(str(name), str(preset))[str(key)],
}
for _name, _fn in _RESOLVERS.items():
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)


# --- composition ---------------------------------------------------------------------------------
def normalize_overrides(overrides: Sequence[str]) -> list[str]:
    """``+experiment=NAME`` → ``experiment=NAME``: ``train.yaml`` lists the ``experiment`` group before
    ``debug`` (so a debug preset is applied after the recipe), and Hydra refuses to append a group that
    is already in the defaults list. Both spellings select the same recipe."""
    return [f"experiment={o[len('+experiment='):]}" if o.startswith("+experiment=") else o for o in overrides]


def compose_config(
    overrides: Sequence[str] = (),
    *,
    output_dir: Optional[str | Path] = None,
    config_dir: Optional[str | Path] = None,
) -> DictConfig:
    """Compose ``train.yaml`` with ``overrides`` outside a Hydra run (tests, notebooks, tools).

    ``paths.output_dir`` normally comes from Hydra's run directory; pass ``output_dir`` here instead.
    Raises :class:`ConfigError` naming the key for an override Hydra cannot apply.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    overrides = normalize_overrides(overrides)
    if output_dir is not None:
        overrides.append(f"paths.output_dir={Path(output_dir).resolve()}")
    directory = Path(config_dir or CONFIG_DIR).resolve()
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(directory), version_base="1.3", job_name="trellis2_train"):
            cfg = compose(config_name=CONFIG_NAME, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(_composition_message(exc)) from None
    return finalize_config(cfg)


def _composition_message(exc: BaseException) -> str:
    text = str(exc).strip()
    cause = exc.__cause__ or exc.__context__
    if cause is not None and str(cause).strip() and str(cause).strip() not in text:
        text += f" ({str(cause).strip().splitlines()[0]})"
    return text


def finalize_config(cfg: DictConfig) -> DictConfig:
    """Drop what a debug preset patched into callbacks or loggers the run does not have.

    A preset (``conf/debug/*.yaml``) tunes e.g. ``callbacks.model_checkpoint.every_n_train_steps``; when
    the run disabled that callback (``callbacks.model_checkpoint=null`` or ``callbacks=none``) the patch
    is a bare fragment (no ``name``/``_target_``) and must not revive it. Idempotent.
    """
    cfg = cfg.copy()
    if not cfg.get("debug_preset"):
        return cfg
    with open_struct(cfg):
        for group in ("callbacks", "logger"):
            node = cfg.get(group)
            if not isinstance(node, DictConfig):
                continue
            for key in list(node.keys()):
                spec = node.get(key)
                if isinstance(spec, DictConfig) and "name" not in spec and "_target_" not in spec:
                    log.info("debug=%s: %s.%s is not part of this run; the preset's patch is dropped",
                             cfg.debug_preset, group, key)
                    node.pop(key)
    return cfg


def to_plain(node: Any) -> Any:
    """A config node as plain Python containers (interpolations resolved); other values as they are."""
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


class open_struct:
    def __init__(self, cfg: DictConfig):
        self.cfg, self.was_struct = cfg, OmegaConf.is_struct(cfg)

    def __enter__(self):
        OmegaConf.set_struct(self.cfg, False)

    def __exit__(self, *exc):
        OmegaConf.set_struct(self.cfg, self.was_struct)
