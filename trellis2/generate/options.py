"""Checks of ``python -m trellis2.generate``'s settings, made before any model loads, and the names of its
outputs.

* :func:`check_command_line` — every ``key=value`` of the command line names a setting of
  ``conf/generate.yaml`` (a misspelled key names the closest one);
* :func:`check_options` — the values: ``texture_size`` a power of two, ``decimation_target`` and the
  sampler ``steps`` positive, ``lora_scale.<stage>`` a number >= 0, ``device`` one that exists here, ...;
* :func:`output_names` — one output name per input, unique: an input's file stem, or ``<stem>_<suffix>``
  for inputs that share a stem (``x.png`` and ``x.webp`` give ``x_png`` and ``x_webp``);
* :func:`check_inputs_kept` — no output file of a run is one of its inputs (``image=DIR output=DIR`` would
  write the preview ``photo.png`` over the input ``photo.png``): such a run is refused before any work.

Each failed check raises :class:`OptionError`, whose message starts with the setting's name. No torch here
(the command line is checked before torch loads).
"""

from __future__ import annotations

import difflib
import re
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

__all__ = ["EXIT_FAILED", "EXIT_CONFIG_ERROR", "OptionError", "OUTPUT_SUFFIXES", "setting_keys", "check_command_line", "check_options",
           "output_names", "output_files", "check_inputs_kept"]

EXIT_FAILED, EXIT_CONFIG_ERROR = 1, 2  # the command's statuses: a generation failed; a bad setting or input

OUTPUT_SUFFIXES = (".glb", ".png", ".json", "_input.png")
"""The files a run writes per input: ``<name>.glb``, the preview ``<name>.png``, ``<name>.json`` and the
conditioning image ``<name>_input.png``."""

_DEVICE = re.compile(r"^(auto|cpu|cuda|cuda:\d+)$")
_PRECISIONS = ("fp32", "bf16")


class OptionError(ValueError):
    """A setting of ``python -m trellis2.generate`` is unknown or has a bad value; the message starts with
    its name."""


def setting_keys(config: Mapping[str, Any], prefix: str = "") -> list[str]:
    """The dotted keys of a settings mapping, its inner mappings' keys included (``samplers``,
    ``samplers.tex_slat``, ``samplers.tex_slat.steps``, ...); Hydra's own ``hydra`` and ``defaults`` left out."""
    keys = []
    for key, value in config.items():
        if not prefix and key in ("hydra", "defaults"):
            continue
        path = f"{prefix}{key}"
        keys.append(path)
        if isinstance(value, Mapping):
            keys.extend(setting_keys(value, f"{path}."))
    return keys


def check_command_line(args: Sequence[str], config_file: Path) -> None:
    """Every ``key=value`` argument (``+key=``, ``++key=`` too) names a setting of ``config_file``; Hydra's
    own (``hydra.*``, ``hydra/...``) and flags are left to Hydra."""
    known = setting_keys(OmegaConf.to_container(OmegaConf.load(config_file), resolve=False))
    for arg in args:
        if arg.startswith("-") or "=" not in arg:
            continue
        key = arg.split("=", 1)[0].lstrip("+~")
        if key == "hydra" or key.startswith(("hydra.", "hydra/")) or key in known:
            continue
        close = difflib.get_close_matches(key, known, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise OptionError(f"{key}: not a setting ({hint}--help lists them)")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _positive_int(name: str, value: Any, minimum: int = 1) -> None:
    if value is not None and not (_is_int(value) and value >= minimum):
        raise OptionError(f"{name}: {value!r} is not an integer >= {minimum}")


def _check_sampler(where: str, params: Mapping[str, Any]) -> None:
    _positive_int(f"{where}.steps", params.get("steps"))
    for key, ok, what in (("sigma_min", lambda v: 0.0 <= v < 1.0, "in [0, 1)"),
                          ("guidance_strength", lambda v: v >= 0.0, ">= 0"),
                          ("guidance_rescale", lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
                          ("rescale_t", lambda v: v > 0.0, "> 0")):
        value = params.get(key)
        if value is not None and not (_is_number(value) and ok(value)):
            raise OptionError(f"{where}.{key}: {value!r} is not a number {what}")
    interval = params.get("guidance_interval")
    if interval is not None:
        good = (isinstance(interval, (list, tuple)) and len(interval) == 2 and all(_is_number(v) for v in interval)
                and 0.0 <= interval[0] <= interval[1] <= 1.0)
        if not good:
            raise OptionError(f"{where}.guidance_interval: {interval!r} is not [low, high] with 0 <= low <= high <= 1")


def check_options(cfg: DictConfig, *, cuda_devices: int) -> None:
    """The values of the composed settings, before anything is loaded; ``cuda_devices``: how many CUDA devices
    this machine has (0 without CUDA)."""
    size = cfg.texture_size
    if size is not None and not (_is_int(size) and size >= 8 and size & (size - 1) == 0):
        raise OptionError(f"texture_size: {size!r} is not a power of two >= 8 (e.g. 1024, 2048, 4096)")
    _positive_int("decimation_target", cfg.decimation_target)
    _positive_int("preview_resolution", cfg.preview_resolution)
    _positive_int("threads", cfg.threads)
    _positive_int("max_num_tokens", cfg.max_num_tokens)
    _positive_int("ss_fallback_topk", cfg.ss_fallback_topk)
    _positive_int("resolution", cfg.resolution)
    if not _is_int(cfg.seed):
        raise OptionError(f"seed: {cfg.seed!r} is not an integer")
    for key in ("preview", "progress"):
        if not isinstance(cfg[key], bool):
            raise OptionError(f"{key}: {cfg[key]!r} is not true or false")
    if cfg.low_vram is not None and not isinstance(cfg.low_vram, bool):
        raise OptionError(f"low_vram: {cfg.low_vram!r} is not true, false or null")
    if str(cfg.precision) not in _PRECISIONS:
        raise OptionError(f"precision: {cfg.precision!r} is not one of {list(_PRECISIONS)}")
    device = str(cfg.device)
    if not _DEVICE.match(device):
        raise OptionError(f"device: {device!r} is not auto, cpu, cuda or cuda:N")
    if device.startswith("cuda"):
        index = int(device.split(":")[1]) if ":" in device else 0
        if cuda_devices == 0:
            raise OptionError(f"device: {device} asked for, but CUDA is not available here (use device=cpu or auto)")
        if index >= cuda_devices:
            raise OptionError(f"device: {device} asked for, but this machine has {cuda_devices} CUDA device(s)")
    samplers = OmegaConf.to_container(cfg.samplers, resolve=True)
    for stage, params in samplers.items():
        _check_sampler(f"samplers.{stage}", params or {})
    for stage, scale in OmegaConf.to_container(cfg.lora_scale, resolve=True).items():
        if scale is not None and not (_is_number(scale) and scale >= 0):
            raise OptionError(f"lora_scale.{stage}: {scale!r} is not a number >= 0 (0: the base models)")


def output_names(inputs: Sequence[Path]) -> list[str]:
    """One name per input, unique (case-insensitively): the file's stem, or ``<stem>_<suffix>`` where stems
    are shared (``x.png`` and ``x.webp`` give ``x_png`` and ``x_webp``), with ``_2``, ``_3``, ... where that
    still repeats a name."""
    stems: dict[str, int] = {}
    for path in inputs:
        stems[path.stem.casefold()] = stems.get(path.stem.casefold(), 0) + 1
    names: list[str] = []
    used: set[str] = set()
    for path in inputs:
        name = path.stem if stems[path.stem.casefold()] == 1 else f"{path.stem}_{path.suffix.lstrip('.').lower()}"
        candidate, n = name, 1
        while candidate.casefold() in used:
            n += 1
            candidate = f"{name}_{n}"
        used.add(candidate.casefold())
        names.append(candidate)
    return names


def output_files(out_dir: Path, name: str, views: int = 1) -> list[Path]:
    """The files a run writes for the output ``name`` (:data:`OUTPUT_SUFFIXES`; for ``views`` views of one
    object also ``<name>_input_2.png``, ... ``<name>_input_<views>.png``)."""
    return [*(out_dir / f"{name}{suffix}" for suffix in OUTPUT_SUFFIXES),
            *(out_dir / f"{name}_input_{k}.png" for k in range(2, int(views) + 1))]


def check_inputs_kept(out_dir: Path, names: Iterable[str], inputs: Iterable[Path],
                      views: Optional[Iterable[int]] = None) -> None:
    """No file written to ``out_dir`` for ``names`` (``views``: each one's number of views, default 1) is one
    of ``inputs``: otherwise the run is refused."""
    kept = {p.resolve(): p for p in inputs}
    names = list(names)
    for name, count in zip(names, views if views is not None else [1] * len(names)):
        for out in output_files(out_dir, name, count):
            if out.resolve() in kept:
                raise OptionError(f"output: writing {out.name} to {out_dir} would overwrite the input "
                                  f"{kept[out.resolve()]}; choose another output folder")
