"""Pipeline folders: the official release layout, trellis2's own layout, and mixes of the two.

Official (``microsoft/TRELLIS.2-4B``): ``pipeline.json`` = ``{"name": "Trellis2ImageTo3DPipeline", "args":
{...}}`` whose ``models`` map the eight keys of :data:`~trellis2.pipelines.release.MODEL_KEYS` to
``ckpts/<x>`` (``<x>.json`` ``{name, args}`` + ``<x>.safetensors``, loaded non-strictly), with the sampler
blocks ``<stage>_sampler`` = ``{name, args: {sigma_min}, params: {...}}``, ``shape_slat_normalization`` /
``tex_slat_normalization`` = ``{mean[32], std[32]}``, ``image_cond_model`` = ``{name:
DinoV3FeatureExtractor, args: {model_name, image_size}}``, ``rembg_model`` = ``{name: BiRefNet, args:
{model_name}}``, ``default_pipeline_type`` and ``low_vram``.

trellis2's own: ``pipeline.yaml`` with the same keys (the ``args`` block at the top level, or under
``args``). Each ``models`` entry may be an official checkpoint (``<x>.json`` is ``{name, args}``) or a module
exported by ``tools/export_weights.py`` (``<x>.json`` has ``format: trellis2.weights/1``), so any mix works.
Sampler names may be official class names or ``FLOW_SAMPLERS`` names; ``image_cond_model`` /
``rembg_model`` names may be official classes or registry names (``dinov3``, ``birefnet``, ``rembg``,
``none``). Relative paths are taken from the pipeline folder; a model entry with a Hugging Face repo prefix
(``microsoft/TRELLIS-image-large/ckpts/ss_dec_conv3d_16l8_fp16``, as the release's SS decoder) falls back to
``ckpts/<file name>`` of the folder, then to that repo's snapshot in the local Hugging Face cache. The folder
itself may be given as a repo id (``microsoft/TRELLIS.2-4B``) found in that cache (:mod:`trellis2.pipelines.hub`).

Texturing (mesh + image → PBR textures) reads ``texturing_pipeline.yaml`` or the release's
``texturing_pipeline.json`` of the same folder (:func:`read_texturing_spec`): the same keys, with the models of
:data:`~trellis2.pipelines.release.TEXTURING_MODEL_KEYS`, the one ``tex_slat_sampler`` block and an optional
``resolution`` (the O-Voxel resolution of the given mesh; 1024 when absent, as the release).

A ``pipeline.yaml`` (or ``texturing_pipeline.yaml``) may name a ``base`` pipeline folder (relative to its own
folder, e.g. ``base: ../TRELLIS.2-4B``): the base's file is read (its paths taken from the base folder, which
is referenced, not copied) and this file's keys replace the base's, ``models`` entry by entry.

``adapters`` maps flow models (:data:`~trellis2.pipelines.release.STAGE_FLOW_MODELS`) to LoRA adapter folders
(``adapter_config.json`` + ``adapter_model.safetensors``, what a ``finetune=lora`` run writes):
``{shape_slat_flow_model_512: {path: adapters/model, scale: 1.0, check_base: true}}`` or just ``{<model>:
<path>}``; paths relative to the file's folder, ``scale`` (default 1) multiplies the adapter's ``alpha / r``
(``lora_scale`` of the loaders overrides it per stage; 0 gives the base model's output exactly). Loading
checks the base model's weights against the base hash the adapter records and refuses others (a
:class:`~trellis2.models.finetune.FinetuneError`) unless ``check_base: false``.

A key that is neither one of the release's (:data:`~trellis2.pipelines.release.RELEASE_PIPELINE_KEYS`, known
to both readers) nor trellis2's own (``resolution``, ``name``) is ignored with a warning naming it and the
closest known key (a misspelled ``shape_slat_samplr`` would otherwise silently keep the default sampler); so
is an unknown key of a sampler block.
"""

from __future__ import annotations

import difflib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

import torch
from omegaconf import OmegaConf
from torch import nn

from trellis2.flow import build_flow_sampler
from trellis2.flow.samplers import FlowSampler
from trellis2.models.adapters import load_adapter, set_adapter_scale
from trellis2.models.conditioners import ImageConditioner, build_conditioner
from trellis2.models.loading import load_model
from trellis2.pipelines.background import BackgroundRemover, ModelFileNotFoundError, build_background_remover
from trellis2.pipelines.hub import PretrainedNotFoundError, cached_snapshot, is_repo_id, resolve_pretrained
from trellis2.pipelines.release import (DEFAULT_PIPELINE_TYPE, MODEL_KEYS, OFFICIAL_SAMPLER_NAMES,
                                        OFFICIAL_SAMPLER_PARAMS, OFFICIAL_SIGMA_MIN, PIPELINE_TYPES,
                                        RELEASE_PIPELINE_KEYS, STAGE_FLOW_MODELS, STAGES, TEXTURING_MODEL_KEYS,
                                        TEXTURING_STAGES)
from trellis2.registry import FLOW_SAMPLERS

__all__ = ["PipelineConfigError", "SamplerSpec", "AdapterSpec", "PipelineSpec", "check_lora_scale", "read_pipeline_spec", "read_texturing_spec",
           "model_files", "load_pipeline_models", "paper_models_on_meta", "PIPELINE_FILES", "TEXTURING_FILES"]

PIPELINE_FILES = ("pipeline.yaml", "pipeline.json")
TEXTURING_FILES = ("texturing_pipeline.yaml", "texturing_pipeline.json")
_CONDITIONER_NAMES = {"DinoV3FeatureExtractor": "dinov3", "DinoV2FeatureExtractor": "dinov2"}
_REMOVER_NAMES = {"BiRefNet": "birefnet"}
_SAMPLER_PARAM_KEYS = {"steps", "guidance_strength", "guidance_rescale", "guidance_interval", "rescale_t"}
_OWN_KEYS = ("resolution", "name", "base", "adapters")  # texturing's O-Voxel resolution; the class name of args
# at the top level; the base pipeline folder; the LoRA adapters of flow models
_ADAPTER_KEYS = ("path", "scale", "check_base")
DEFAULT_ADAPTER_SCALE = 1.0
_STAGE_OF = {key: stage for stage, keys in STAGE_FLOW_MODELS.items() for key in keys}
_SAMPLER_BLOCK_KEYS = ("name", "args", "params")

log = logging.getLogger(__name__)


def _warn_unknown(keys: Iterable[Any], known: Sequence[str], where: str) -> None:
    """One warning per key outside ``known``, naming the closest known one."""
    for key in keys:
        if key in known:
            continue
        close = difflib.get_close_matches(str(key), list(known), n=1)
        hint = f"did you mean {close[0]!r}?" if close else f"known: {', '.join(sorted(known))}"
        log.warning("%s: unknown key %r ignored (%s)", where, key, hint)


class PipelineConfigError(ValueError):
    """A pipeline file is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class SamplerSpec:
    """One stage's sampler: ``FLOW_SAMPLERS`` name, ``sigma_min`` and its ``sample`` parameters."""

    name: str
    sigma_min: float
    params: dict

    def __post_init__(self):
        FLOW_SAMPLERS.get(self.name)  # an unknown name fails here, listing the known ones

    def build(self) -> FlowSampler:
        return build_flow_sampler(self.name, self.sigma_min)

    def with_overrides(self, overrides: Optional[Mapping[str, Any]], where: str = "sampler") -> "SamplerSpec":
        if not overrides:
            return self
        overrides = dict(overrides)
        name = overrides.pop("name", self.name)
        sigma_min = float(overrides.pop("sigma_min", self.sigma_min))
        _check_params(overrides, where)
        return SamplerSpec(OFFICIAL_SAMPLER_NAMES.get(name, name), sigma_min, {**self.params, **overrides})


def _check_params(params: Mapping[str, Any], where: str) -> None:
    unknown = sorted(set(params) - _SAMPLER_PARAM_KEYS)
    if unknown:
        raise PipelineConfigError(f"{where}: unknown sampler parameter(s) {unknown}; known: {sorted(_SAMPLER_PARAM_KEYS)}")


@dataclass(frozen=True)
class AdapterSpec:
    """One model's LoRA adapter: its folder, its default scale and whether its base hash is checked."""

    path: Path
    scale: float = DEFAULT_ADAPTER_SCALE
    check_base: bool = True


def _resolve_model(root: Optional[Path], value: Union[str, Path]) -> Path:
    """A model entry ``<x>`` (no suffix) relative to ``root``, falling back to ``ckpts/<file name>`` of it, and
    for an entry naming another Hugging Face repo (the release's SS decoder) to that repo's cached snapshot."""
    value = Path(value)
    base = value if value.is_absolute() or root is None else root / value
    if root is not None and not base.with_suffix(".json").is_file():
        fallback = root / "ckpts" / value.name
        if fallback.with_suffix(".json").is_file():
            return fallback
        repo = "/".join(value.parts[:2])
        if len(value.parts) > 2 and is_repo_id(repo):
            try:
                cached = cached_snapshot(repo).joinpath(*value.parts[2:])
            except PretrainedNotFoundError:
                return base
            if cached.with_suffix(".json").is_file():
                return cached
    return base


@dataclass
class PipelineSpec:
    """A parsed pipeline folder (nothing loaded yet)."""

    root: Optional[Path]
    source: str
    models: dict[str, str]
    samplers: dict[str, SamplerSpec]
    normalization: dict[str, Optional[tuple[list[float], list[float]]]]
    image_cond_model: Optional[dict]
    rembg_model: Optional[dict]
    default_pipeline_type: str = DEFAULT_PIPELINE_TYPE
    low_vram: bool = True
    extra: dict = field(default_factory=dict)
    adapters: dict[str, AdapterSpec] = field(default_factory=dict)

    def adapter_stages(self, keys: Iterable[str] = MODEL_KEYS) -> dict[str, float]:
        """``{stage: default scale}`` of the stages whose flow models among ``keys`` have adapters (the
        largest scale of its models' entries), in stage order."""
        keys = set(keys)
        scales: dict[str, float] = {}
        for stage, models in STAGE_FLOW_MODELS.items():
            found = [self.adapters[k].scale for k in models if k in keys and k in self.adapters]
            if found:
                scales[stage] = max(found)
        return scales

    # -- resolving ---------------------------------------------------------------------------------
    def model_path(self, key: str) -> Path:
        """``<x>`` (without suffix) of model ``key``: relative to the folder, with the repo-prefix fallback."""
        if key not in self.models:
            raise PipelineConfigError(f"{self.source}: models has no entry {key!r} (has {sorted(self.models)})")
        return _resolve_model(self.root, self.models[key])

    def local_path(self, value: str) -> str:
        """A conditioner / remover ``model`` entry: a folder-relative path if it exists there, else as is."""
        if self.root is not None and not Path(value).is_absolute() and (self.root / value).exists():
            return str(self.root / value)
        return value

    def conditioner_spec(self) -> dict:
        if self.image_cond_model is None:
            raise PipelineConfigError(f"{self.source}: no image_cond_model")
        name = str(self.image_cond_model.get("name", ""))
        args = dict(self.image_cond_model.get("args", {}))
        spec: dict[str, Any] = {"name": _CONDITIONER_NAMES.get(name, name)}
        model = args.pop("model_name", args.pop("model", None))
        if model is not None:
            spec["model"] = self.local_path(str(model))
        spec.update(args)
        return spec

    def remover_spec(self) -> dict:
        if self.rembg_model is None:
            return {"name": "none"}
        name = str(self.rembg_model.get("name", "none"))
        args = dict(self.rembg_model.get("args", {}))
        spec: dict[str, Any] = {"name": _REMOVER_NAMES.get(name, name)}
        model = args.pop("model_name", args.pop("model", None))
        if model is not None:
            spec["model"] = self.local_path(str(model))
        spec.update(args)
        return spec

    def build_conditioner(self) -> ImageConditioner:
        return build_conditioner(self.conditioner_spec())

    def build_remover(self, override: Any = None) -> BackgroundRemover:
        return build_background_remover(override if override is not None else self.remover_spec())


def _read_args(path: Path) -> dict[str, Any]:
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            data = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except (OSError, ValueError) as exc:
        raise PipelineConfigError(f"{path}: unreadable pipeline file ({exc})") from exc
    if not isinstance(data, dict):
        raise PipelineConfigError(f"{path}: a pipeline file is a mapping")
    args = data.get("args", data) if ("args" in data or path.suffix == ".json") else data
    if not isinstance(args, dict):
        raise PipelineConfigError(f"{path}: 'args' must be a mapping")
    return args


def _local(root: Path, value: Any) -> Any:
    path = Path(str(value))
    return str(root / path) if not path.is_absolute() and (root / path).exists() else value


def _absolute_paths(args: dict[str, Any], root: Path) -> dict[str, Any]:
    """``args`` of a base pipeline file with its paths taken from its folder ``root`` (models, adapters,
    conditioner and remover models), so a file in another folder can extend it."""
    args = dict(args)
    if isinstance(args.get("models"), Mapping):
        args["models"] = {k: str(_resolve_model(root, v)) for k, v in args["models"].items()}
    if isinstance(args.get("adapters"), Mapping):
        adapters = {}
        for k, v in args["adapters"].items():
            entry = dict(v) if isinstance(v, Mapping) else {"path": v}
            if "path" in entry and not Path(str(entry["path"])).is_absolute():
                entry["path"] = str(root / str(entry["path"]))
            adapters[k] = entry
        args["adapters"] = adapters
    for key in ("image_cond_model", "rembg_model"):
        block = args.get(key)
        if isinstance(block, Mapping) and isinstance(block.get("args"), Mapping):
            inner = dict(block["args"])
            for name in ("model_name", "model"):
                if inner.get(name) is not None:
                    inner[name] = _local(root, inner[name])
            args[key] = {**block, "args": inner}
    return args


def _read_with_base(file: Path, names: tuple, seen: tuple = ()) -> dict[str, Any]:
    """The ``args`` of a pipeline file, over those of its ``base`` pipeline folder (recursively) when it
    names one: this file's keys replace the base's, ``models`` and ``adapters`` entry by entry."""
    args = _read_args(file)
    base = args.get("base")
    if base is None:
        return args
    base_path = Path(str(base))
    base_path = (base_path if base_path.is_absolute() else file.parent / base_path).resolve()
    if not base_path.exists() and is_repo_id(str(base)):  # ``base: microsoft/TRELLIS.2-4B``: the cached release
        base_path = Path(str(base))
    try:
        base_file, base_root = _pipeline_file(base_path, names)
    except FileNotFoundError as exc:  # PretrainedNotFoundError too: says where the cache was searched
        raise PipelineConfigError(f"{file}: base: {exc}") from exc
    if base_file.resolve() in seen or base_file.resolve() == file.resolve():
        raise PipelineConfigError(f"{file}: base: {base_file} is already one of this pipeline's bases (a cycle)")
    base_args = _absolute_paths(_read_with_base(base_file, names, (*seen, file.resolve())), base_root)
    merged = {**base_args, **{k: v for k, v in args.items() if k != "base"}}
    for key in ("models", "adapters"):
        if isinstance(base_args.get(key), Mapping) and isinstance(args.get(key), Mapping):
            merged[key] = {**base_args[key], **args[key]}
    merged.pop("base", None)
    return merged


def _adapters(args: Mapping[str, Any], root: Optional[Path], source: str,
              model_keys: tuple) -> dict[str, AdapterSpec]:
    block = args.get("adapters") or {}
    if not isinstance(block, Mapping):
        raise PipelineConfigError(f"{source}: adapters must map flow models to adapter folders")
    known = [k for k in model_keys if k in _STAGE_OF]
    adapters: dict[str, AdapterSpec] = {}
    for key, entry in block.items():
        if key not in known:
            raise PipelineConfigError(f"{source}: adapters: {key!r} is not a flow model of this pipeline; known: "
                                      f"{', '.join(known)}")
        entry = dict(entry) if isinstance(entry, Mapping) else {"path": entry}
        unknown = sorted(set(entry) - set(_ADAPTER_KEYS))
        if unknown or "path" not in entry:
            raise PipelineConfigError(f"{source}: adapters.{key}: an entry is a path or {{path, scale, check_base}}"
                                      f" (got keys {sorted(entry)})")
        path = Path(str(entry["path"]))
        path = path if path.is_absolute() or root is None else root / path
        if not (path / "adapter_config.json").is_file():
            raise PipelineConfigError(f"{source}: adapters.{key}: {path} is not an adapter folder (it holds "
                                      "adapter_config.json and adapter_model.safetensors)")
        scale = entry.get("scale", DEFAULT_ADAPTER_SCALE)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale >= 0:
            raise PipelineConfigError(f"{source}: adapters.{key}.scale: {scale!r} is not a number >= 0")
        check_base = entry.get("check_base", True)
        if not isinstance(check_base, bool):
            raise PipelineConfigError(f"{source}: adapters.{key}.check_base: {check_base!r} is not true or false")
        adapters[key] = AdapterSpec(path, float(scale), check_base)
    return adapters


def _sampler(args: Mapping[str, Any], stage: str, source: str) -> SamplerSpec:
    block = args.get(f"{stage}_sampler") or {}
    if not isinstance(block, Mapping):
        raise PipelineConfigError(f"{source}: {stage}_sampler must be a mapping")
    _warn_unknown(block, _SAMPLER_BLOCK_KEYS, f"{source}: {stage}_sampler")
    name = str(block.get("name", "euler"))
    sigma_min = float((block.get("args") or {}).get("sigma_min", OFFICIAL_SIGMA_MIN))
    params = dict(block.get("params") or {})
    _check_params(params, f"{source}: {stage}_sampler.params")
    return SamplerSpec(OFFICIAL_SAMPLER_NAMES.get(name, name), sigma_min, {**OFFICIAL_SAMPLER_PARAMS[stage], **params})


def _normalization(args: Mapping[str, Any], key: str, source: str) -> Optional[tuple[list[float], list[float]]]:
    block = args.get(key)
    if block is None:
        return None
    try:
        mean, std = [float(v) for v in block["mean"]], [float(v) for v in block["std"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise PipelineConfigError(f"{source}: {key} needs numeric 'mean' and 'std' lists ({exc})") from exc
    if len(mean) != len(std) or not all(s > 0 for s in std):
        raise PipelineConfigError(f"{source}: {key}: mean and std need equal lengths and std > 0")
    return mean, std


def spec_from_args(args: Mapping[str, Any], root: Optional[Path] = None, source: str = "<args>", *,
                   model_keys: tuple = MODEL_KEYS, stages: tuple = STAGES) -> PipelineSpec:
    """A :class:`PipelineSpec` from an ``args`` block (official or own) that needs the models ``model_keys``
    and the sampler blocks ``stages`` (the image-to-3D ones by default); other keys go to ``extra``."""
    models = args.get("models")
    if not isinstance(models, Mapping):
        raise PipelineConfigError(f"{source}: 'models' must map the model keys {list(model_keys)} to checkpoint paths")
    missing = [k for k in model_keys if k not in models]
    if missing:
        raise PipelineConfigError(f"{source}: models lacks {missing}")
    ptype = str(args.get("default_pipeline_type", DEFAULT_PIPELINE_TYPE))
    if ptype not in PIPELINE_TYPES:
        raise PipelineConfigError(f"{source}: default_pipeline_type {ptype!r} is not one of {list(PIPELINE_TYPES)}")
    _warn_unknown(args, (*RELEASE_PIPELINE_KEYS, *_OWN_KEYS), source)
    known = {"models", "default_pipeline_type", "low_vram", "image_cond_model", "rembg_model",
             "shape_slat_normalization", "tex_slat_normalization", *(f"{s}_sampler" for s in stages)}
    return PipelineSpec(
        root=root, source=source, models={k: str(v) for k, v in models.items()},
        samplers={s: _sampler(args, s, source) for s in stages},
        normalization={"shape": _normalization(args, "shape_slat_normalization", source),
                       "tex": _normalization(args, "tex_slat_normalization", source)},
        image_cond_model=dict(args["image_cond_model"]) if args.get("image_cond_model") else None,
        rembg_model=dict(args["rembg_model"]) if args.get("rembg_model") else None,
        default_pipeline_type=ptype, low_vram=bool(args.get("low_vram", True)),
        extra={k: v for k, v in args.items() if k not in known and k != "adapters"},
        adapters=_adapters(args, root, source, model_keys))


def _pipeline_file(path: Union[str, Path], names: tuple) -> tuple[Path, Path]:
    """``(file, folder)`` of a pipeline folder (the first of ``names`` found there) or of a pipeline file; a
    Hugging Face repo id not present locally is its snapshot in the local cache (:mod:`trellis2.pipelines.hub`)."""
    path = resolve_pretrained(path)
    if path.is_file():
        return path, path.parent
    if path.is_dir():
        found = [path / n for n in names if (path / n).is_file()]
        if not found:
            raise FileNotFoundError(f"{path}: no pipeline file ({' or '.join(names)}) in the folder")
        return found[0], path
    raise FileNotFoundError(f"pipeline folder not found: {path}")


def read_pipeline_spec(path: Union[str, Path]) -> PipelineSpec:
    """Parse a pipeline folder (``pipeline.yaml`` preferred over ``pipeline.json``), one of those files, or a
    Hugging Face repo id in the local cache (``microsoft/TRELLIS.2-4B``)."""
    file, root = _pipeline_file(path, PIPELINE_FILES)
    return spec_from_args(_read_with_base(file, PIPELINE_FILES), root=root, source=str(file))


def read_texturing_spec(path: Union[str, Path]) -> PipelineSpec:
    """Parse the texturing pipeline of a folder (``texturing_pipeline.yaml`` preferred over the release's
    ``texturing_pipeline.json``) or such a file; ``extra["resolution"]`` is its optional O-Voxel resolution."""
    file, root = _pipeline_file(path, TEXTURING_FILES)
    return spec_from_args(_read_with_base(file, TEXTURING_FILES), root=root, source=str(file),
                          model_keys=TEXTURING_MODEL_KEYS,
                          stages=TEXTURING_STAGES)


def model_files(spec: PipelineSpec, key: str) -> tuple[Path, Path]:
    """The ``.json`` config and ``.safetensors`` weights of model ``key``; ``ModelFileNotFoundError`` names
    the missing one and where it goes."""
    base = spec.model_path(key)
    config, weights = base.with_suffix(".json"), base.with_suffix(".safetensors")
    hint = (f"put the checkpoint's {config.name} and {weights.name} in {config.parent} (the release's "
            f"ckpts/ files, or a module written by tools/export_weights.py)")
    if not config.is_file():
        raise ModelFileNotFoundError(f"model {key!r}: {config} not found; {hint}")
    if not weights.is_file():
        raise ModelFileNotFoundError(f"model {key!r}: weights {weights} not found; {hint}")
    return config, weights


def check_lora_scale(spec: PipelineSpec, lora_scale: Optional[Mapping[str, Any]],
                     keys: Iterable[str] = MODEL_KEYS) -> dict[str, float]:
    """The scales ``lora_scale`` gives (``{stage: scale}``; None values, the adapter entries' own scales, left
    out). A stage that has no adapter in ``spec`` (or is no stage), or a scale that is not a number >= 0, is a
    :class:`PipelineConfigError` naming it."""
    adapted, scales = spec.adapter_stages(keys), {}
    for stage, value in (lora_scale or {}).items():
        if value is None:
            continue
        if stage not in adapted:
            have = f"the adapted stages: {', '.join(adapted)}" if adapted else "this pipeline has no adapters"
            raise PipelineConfigError(f"lora_scale.{stage}: no adapter on this stage ({have}; stages: "
                                      f"{', '.join(STAGES)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
            raise PipelineConfigError(f"lora_scale.{stage}: {value!r} is not a number >= 0")
        scales[stage] = float(value)
    return scales


def load_pipeline_models(spec: PipelineSpec, keys=MODEL_KEYS,
                         lora_scale: Optional[Mapping[str, Any]] = None) -> dict[str, nn.Module]:
    """Models ``keys`` of a pipeline folder (official checkpoints or trellis2 exports), frozen, in eval mode,
    with the adapters of ``spec.adapters`` on (unmerged) at their stage's scale (:func:`check_lora_scale`).

    Loaded non-strictly, as the official loader: derived buffers such as the SS flow's RoPE phases may be
    absent from the file, but every parameter must be there with its shape.
    """
    scales = check_lora_scale(spec, lora_scale, keys)
    models = {}
    for key in keys:
        config, weights = model_files(spec, key)
        model = load_model(config, weights=weights, strict=False, what=f"model {key!r}")
        adapter = spec.adapters.get(key)
        if adapter is not None:
            load_adapter(model, adapter.path, check_base=adapter.check_base, what=f"model {key!r} ({weights})")
            set_adapter_scale(model, scales.get(_STAGE_OF[key], adapter.scale))
        models[key] = model.eval().requires_grad_(False)
    return models


def paper_models_on_meta(configs: Mapping[str, Mapping[str, Any]]) -> dict[str, nn.Module]:
    """Every model of ``{key: {name, args}}`` built on the meta device (no memory, no weights)."""
    with torch.device("meta"):
        return {k: load_model(c) for k, c in configs.items()}
