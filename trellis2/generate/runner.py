"""The runs of ``python -m trellis2.generate`` (:mod:`trellis2.generate`): :func:`run` takes the composed
``conf/generate.yaml`` and generates every image (:func:`generate`) or textures a mesh (:func:`texture`),
writing ``<name>.glb``, ``<name>.png``, ``<name>_input.png`` and ``<name>.json`` per input; it returns the
exit status. The settings and the output names are checked first (:mod:`trellis2.generate.options`).

An input may be several views of one object (:func:`list_objects`): ``image=[a.png,b.png]`` (named after
the first) or, with ``multi_image.per_folder=true``, every subfolder of ``image=DIR`` (named after it)."""

from __future__ import annotations

import json
import logging
import sys
import time
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Optional

import torch
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from transformers.utils import logging as transformers_logging

from trellis2.generate.options import (EXIT_CONFIG_ERROR, EXIT_FAILED, OptionError, check_inputs_kept,
                                       check_options, output_names)
from trellis2.ovoxel import AssetLoadError, MeshInputError
from trellis2.pipelines import (PIPELINE_TYPES, ImageTo3DPipeline, PipelineConfigError, TexturingPipeline,
                                load_texturing_mesh, read_pipeline_spec, read_texturing_spec)
from trellis2.pipelines.preprocess import ImageReadError, read_image
from trellis2.pipelines.preview import render_preview
from trellis2.pipelines.release import STAGES, TEXTURING_STAGES
from trellis2.pipelines.stages import multi_image_modes
from trellis2.registry import UnknownPluginError

__all__ = ["IMAGE_SUFFIXES", "EXIT_FAILED", "EXIT_CONFIG_ERROR", "list_images", "list_objects", "generate", "texture",
           "run"]

log = logging.getLogger("trellis2.generate")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")


def _error_line(exc: Exception, path: Optional[Path] = None) -> str:
    """``trellis2.generate: [PATH: ]Type: message``, naming ``path`` once (not when the message does)."""
    where = "" if path is None or str(path) in str(exc) else f"{path}: "
    return f"trellis2.generate: {where}{type(exc).__name__}: {exc}"


def _record_failure(record: dict, path: Path, exc: Exception) -> None:
    """Mark one input's record failed; the error goes to its json and as one line to stderr."""
    record.update({"status": "failed", "error": f"{type(exc).__name__}: {exc}"})
    log.debug("%s failed:\n%s", path, traceback.format_exc())
    print(_error_line(exc, path), file=sys.stderr)


@contextmanager
def _loading_bars(enabled: bool) -> Iterator[None]:
    """The Hugging Face libraries' own progress bars (``Loading weights``) on or off while models load."""
    was = transformers_logging.is_progress_bar_enabled()
    (transformers_logging.enable_progress_bar if enabled else transformers_logging.disable_progress_bar)()
    try:
        yield
    finally:
        (transformers_logging.enable_progress_bar if was else transformers_logging.disable_progress_bar)()


def _save_inputs(result: Any, out_dir: Path, name: str, record: dict) -> None:
    """The preprocessed conditioning image as ``<name>_input.png`` (several views: ``<name>_input.png``,
    ``<name>_input_2.png``, ... in their order)."""
    files = []
    for k, view in enumerate(result.views or [result.image]):
        files.append(f"{name}_input.png" if k == 0 else f"{name}_input_{k + 1}.png")
        view.save(out_dir / files[-1])
    record["outputs"]["input"] = files[0] if len(files) == 1 else files


def _write_record(record: dict, json_path: Path, path: Path, t0: float) -> None:
    """Write one input's ``<name>.json`` (with its total time) and print its one-line status."""
    record["total_s"] = round(time.perf_counter() - t0, 4)
    json_path.write_text(json.dumps(record, indent=2, default=str) + "\n")
    print(f"{path.name}: {record['status']} ({record['total_s']:.1f} s)")


def earlier_outputs(folder: Path) -> set[str]:
    """Names of the files an earlier run wrote into ``folder``: the ``outputs`` of each ``<name>.json`` record
    there (its preview and conditioning images are not new inputs when the output folder is the input one)."""
    names: set[str] = set()
    for record_path in folder.glob("*.json"):
        try:
            outputs = json.loads(record_path.read_text()).get("outputs")
        except (OSError, ValueError, AttributeError):
            continue  # not a record of ours
        if isinstance(outputs, dict):
            for value in outputs.values():
                names.update(str(v) for v in (value if isinstance(value, list) else [value]))
    return names


def list_images(path: Path) -> list[Path]:
    """``path`` itself, or the image files of the folder ``path`` (sorted by name) but those an earlier run
    wrote there (:func:`earlier_outputs`, skipped with a note)."""
    if path.is_dir():
        images = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        written = earlier_outputs(path)
        skipped = [p.name for p in images if p.name in written]
        if skipped:
            print(f"image: skipping {len(skipped)} file(s) of {path} written by an earlier run "
                  f"({', '.join(skipped[:4])}{', ...' if len(skipped) > 4 else ''})", file=sys.stderr)
        return [p for p in images if p.name not in written]
    if path.is_file():
        return [path]
    raise FileNotFoundError(f"image: {path} is neither a file nor a folder")


def list_objects(image: Any, per_folder: bool = False) -> list[tuple[Path, list[Path]]]:
    """``(name path, views)`` per object to generate: each image of ``list_images(image)`` alone; a list of
    image files as the views of one object (named after the first); with ``per_folder``, each subfolder of
    the folder ``image`` holding images, its images (sorted by name) the views (subfolders without images
    and images beside them are not inputs)."""
    if isinstance(image, (list, tuple)):
        if per_folder:
            raise ValueError("multi_image.per_folder: takes image=DIR (its subfolders are the objects), not a list")
        views = [Path(str(p)) for p in image]
        if not views:
            raise ValueError("image: an empty list")
        for p in views:
            if not p.is_file():
                raise FileNotFoundError(f"image: {p} is not a file (a list holds the image files of one object)")
        return [(views[0], views)]
    path = Path(str(image))
    if not per_folder:
        return [(p, [p]) for p in list_images(path)]
    if not path.is_dir():
        raise FileNotFoundError(f"image: multi_image.per_folder takes a folder of subfolders, got {path}")
    objects = [(d, list_images(d)) for d in sorted(p for p in path.iterdir() if p.is_dir())]
    return [(d, views) for d, views in objects if views]


def _image_arg(cfg: DictConfig) -> Any:
    return OmegaConf.to_container(cfg.image, resolve=True) if OmegaConf.is_list(cfg.image) else cfg.image


def _multi_image(cfg: DictConfig) -> dict:
    """The ``multi_image`` modes of the config (``per_folder`` is about the inputs, not the stages)."""
    block = OmegaConf.to_container(cfg.multi_image, resolve=True)
    block.pop("per_folder", None)
    return block


def _views_record(views: list[Path]) -> Any:
    return str(views[0]) if len(views) == 1 else [str(p) for p in views]


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _drop_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


def _sampler_overrides(cfg: DictConfig) -> dict[str, dict]:
    return {k: _drop_none(dict(v)) for k, v in OmegaConf.to_container(cfg.samplers, resolve=True).items()}


def _lora_scale(cfg: DictConfig) -> dict[str, float]:
    return _drop_none(OmegaConf.to_container(cfg.lora_scale, resolve=True))


def _remover(cfg: DictConfig) -> Any:
    return OmegaConf.to_container(cfg.background_remover, resolve=True) \
        if isinstance(cfg.background_remover, DictConfig) else cfg.background_remover


_CONFIG_ERRORS = (FileNotFoundError, PipelineConfigError, UnknownPluginError, ImportError, ValueError, KeyError)


def _cuda_devices() -> int:
    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def texture(cfg: DictConfig) -> int:
    """Texture ``cfg.mesh`` after ``cfg.image``; returns the exit status."""
    try:
        if cfg.type is not None:
            raise ValueError("type: applies to image-to-3D only; texturing takes resolution=")
        if cfg.multi_image.per_folder:
            raise ValueError("multi_image.per_folder: image-to-3D only; texturing takes image=[a.png,b.png]")
        image_arg, mesh_path = _image_arg(cfg), Path(str(cfg.mesh))
        views = [Path(str(p)) for p in image_arg] if isinstance(image_arg, list) else [Path(str(image_arg))]
        for image_path in views:
            if image_path.is_dir():
                raise ValueError(f"image: texturing takes image files, got the folder {image_path}")
        out_dir, name = Path(str(cfg.output)), mesh_path.stem
        check_inputs_kept(out_dir, [name], [*views, mesh_path], [len(views)])
        images = [read_image(p) for p in views]
        multi_image = _multi_image(cfg)
        other = sorted(k for k, v in multi_image.items() if v is not None and k not in ("mode", "tex_slat"))
        if other:
            raise ValueError(f"multi_image.{other[0]}: texturing samples tex_slat only")
        multi_image = multi_image_modes({k: multi_image.get(k) for k in ("mode", "tex_slat")}, TEXTURING_STAGES)
        mesh = load_texturing_mesh(mesh_path)
        samplers = _sampler_overrides(cfg)
        other = sorted(k for k, v in samplers.items() if v and k != "tex_slat")
        if other:
            raise ValueError(f"samplers.{other[0]}: texturing samples tex_slat only")
        lora_scale = _lora_scale(cfg)
        other = sorted(k for k in lora_scale if k not in TEXTURING_STAGES)
        if other:
            raise ValueError(f"lora_scale.{other[0]}: texturing samples tex_slat only")
        spec = read_texturing_spec(str(cfg.pipeline))
        spec.samplers["tex_slat"] = spec.samplers["tex_slat"].with_overrides(samplers.get("tex_slat"),
                                                                            where="samplers.tex_slat")
        with _loading_bars(bool(cfg.progress)):
            pipe = TexturingPipeline.from_spec(spec, device=_device(str(cfg.device)),
                                               background_remover=_remover(cfg), low_vram=cfg.low_vram,
                                               precision=str(cfg.precision), resolution=cfg.resolution,
                                               lora_scale=lora_scale)
    except (ImageReadError, AssetLoadError, MeshInputError, *_CONFIG_ERRORS) as exc:
        print(_error_line(exc), file=sys.stderr)
        return EXIT_CONFIG_ERROR
    out_dir.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {"mesh": str(mesh_path), "image": _views_record(views), "pipeline": str(cfg.pipeline)}
    t0 = time.perf_counter()
    try:
        result = pipe.run(mesh, images, seed=int(cfg.seed), progress=bool(cfg.progress), multi_image=multi_image,
                          **_drop_none({"texture_size": cfg.texture_size}))
        glb = out_dir / f"{name}.glb"
        pipe.export_glb(result, glb, progress=bool(cfg.progress))
        record.update(result.info)
        record["outputs"] = {"glb": glb.name}
        _save_inputs(result, out_dir, name, record)
        if cfg.preview:
            t1 = time.perf_counter()
            render_preview(glb, out_dir / f"{name}.png", int(cfg.preview_resolution), normalize=True,
                           z_up=result.mesh.converted_from_y_up)
            record["timings_s"]["preview"] = round(time.perf_counter() - t1, 4)
            record["outputs"]["preview"] = f"{name}.png"
        record["status"] = "ok"
    except Exception as exc:  # noqa: BLE001 - reported in <name>.json and as one line
        _record_failure(record, mesh_path, exc)
    _write_record(record, out_dir / f"{name}.json", mesh_path, t0)
    return 0 if record["status"] == "ok" else EXIT_FAILED


def generate(cfg: DictConfig) -> int:
    """Run the configured generation (texturing when ``cfg.mesh`` is set); returns the exit status."""
    try:
        check_options(cfg, cuda_devices=_cuda_devices())
    except OptionError as exc:
        print(f"trellis2.generate: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    if cfg.get("mesh") is not None:
        return texture(cfg)
    try:
        ptype = None if cfg.type is None else str(cfg.type)
        if ptype is not None and ptype not in PIPELINE_TYPES:
            raise ValueError(f"type: {ptype!r} is not one of {list(PIPELINE_TYPES)}")
        objects = list_objects(_image_arg(cfg), bool(cfg.multi_image.per_folder))
        if not objects:
            where = "any subfolder of " if cfg.multi_image.per_folder else ""
            raise FileNotFoundError(f"image: no image files ({', '.join(IMAGE_SUFFIXES)}) in {where}{cfg.image}")
        multi_image = multi_image_modes(_multi_image(cfg), STAGES)
        out_dir, names = Path(str(cfg.output)), output_names([path for path, _ in objects])
        check_inputs_kept(out_dir, names, [view for _, views in objects for view in views],
                          [len(views) for _, views in objects])
        spec = read_pipeline_spec(str(cfg.pipeline))
        for stage, params in _sampler_overrides(cfg).items():
            spec.samplers[stage] = spec.samplers[stage].with_overrides(params, where=f"samplers.{stage}")
        with _loading_bars(bool(cfg.progress)):
            pipe = ImageTo3DPipeline.from_spec(
                spec, device=_device(str(cfg.device)), background_remover=_remover(cfg), low_vram=cfg.low_vram,
                precision=str(cfg.precision), lora_scale=_lora_scale(cfg),
                **_drop_none({"max_num_tokens": cfg.max_num_tokens, "ss_fallback_topk": cfg.ss_fallback_topk}))
    except _CONFIG_ERRORS as exc:
        print(_error_line(exc), file=sys.stderr)
        return EXIT_CONFIG_ERROR
    out_dir.mkdir(parents=True, exist_ok=True)
    export = _drop_none({"decimation_target": cfg.decimation_target, "texture_size": cfg.texture_size})
    failed = unreadable = 0
    for (path, views), name in zip(objects, names):
        record: dict[str, Any] = {"image": _views_record(views), "pipeline": str(cfg.pipeline)}
        t0 = time.perf_counter()
        try:
            result = pipe.run(views, pipeline_type=ptype, seed=int(cfg.seed), progress=bool(cfg.progress),
                              multi_image=multi_image)
            glb = out_dir / f"{name}.glb"
            pipe.export_glb(result, glb, progress=bool(cfg.progress), **export)
            record.update(result.info)
            record["outputs"] = {"glb": glb.name}
            _save_inputs(result, out_dir, name, record)
            if cfg.preview:
                t1 = time.perf_counter()
                render_preview(glb, out_dir / f"{name}.png", int(cfg.preview_resolution))
                record["timings_s"]["preview"] = round(time.perf_counter() - t1, 4)
                record["outputs"]["preview"] = f"{name}.png"
            record["status"] = "ok"
        except Exception as exc:  # noqa: BLE001 - one image's failure is reported, the others still run
            failed += 1
            unreadable += isinstance(exc, ImageReadError)
            _record_failure(record, path, exc)
        _write_record(record, out_dir / f"{name}.json", path, t0)
    if failed:
        print(f"trellis2.generate: {failed} of {len(objects)} input(s) failed", file=sys.stderr)
    return EXIT_CONFIG_ERROR if unreadable else EXIT_FAILED if failed else 0


def run(cfg: DictConfig) -> int:
    """:func:`generate` (texturing when ``cfg.mesh`` is set); a configuration error is one line and status 2."""
    try:
        return generate(cfg)
    except OmegaConfBaseException as exc:
        print(f"trellis2.generate: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
