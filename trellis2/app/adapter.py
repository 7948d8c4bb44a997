"""The demo's one contact with the pipelines: what the web page may set, and the calls it makes.

:class:`DemoBackend` wraps a loaded :class:`~trellis2.pipelines.ImageTo3DPipeline` and, when the folder has
one, a :class:`~trellis2.pipelines.TexturingPipeline`. Every default shown on the page is read from the
pipelines themselves — their sampler parameters (the pipeline files', else the official ones), the default
pipeline type, the export defaults of :meth:`~trellis2.pipelines.ImageTo3DPipeline.export_glb` and the
texture size of :meth:`~trellis2.pipelines.TexturingPipeline.run` — so nothing is restated here; the
command line may only replace the export values shown at start (``--texture-size``, ``--decimation-target``).
No gradio in this module: it is plain Python, testable without a web server.
"""

from __future__ import annotations

import inspect
import json
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Union

from PIL import Image

from trellis2.pipelines import (PIPELINE_TYPES, GenerationResult, ImageTo3DPipeline, TexturingPipeline,
                                TexturingResult, preprocess_image)
from trellis2.pipelines.release import STAGES, TEXTURING_STAGES

__all__ = ["MAX_SEED", "SAMPLER_CONTROLS", "TEXTURE_SIZES", "MESH_SUFFIXES", "DemoDefaults", "TexturingDefaults",
           "DemoOutput", "DemoBackend", "TexturingUnavailableError", "random_seed"]

MAX_SEED = 2**31 - 1
SAMPLER_CONTROLS = ("steps", "guidance_strength", "guidance_rescale", "rescale_t")
"""The per-stage sampler parameters the page shows (the guidance interval stays the pipeline's)."""
TEXTURE_SIZES = (256, 512, 1024, 2048, 4096)
MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")  # what the texturing pipeline reads


class TexturingUnavailableError(RuntimeError):
    """The demo was started without a texturing pipeline."""


def random_seed() -> int:
    return secrets.randbelow(MAX_SEED + 1)


def _default(method: Any, name: str) -> Any:
    return inspect.signature(method).parameters[name].default


def _texture_size(value: Any) -> int:
    value = int(value)
    if value not in TEXTURE_SIZES:
        raise ValueError(f"texture_size must be one of {list(TEXTURE_SIZES)}, got {value}")
    return value


@dataclass(frozen=True)
class DemoDefaults:
    """What the page shows before the user changes anything."""

    pipeline_type: str
    pipeline_types: tuple[str, ...]
    samplers: dict[str, dict[str, Any]]  # {stage: {control: value}} for SAMPLER_CONTROLS
    decimation_target: int
    texture_size: int


@dataclass(frozen=True)
class TexturingDefaults:
    """What the texturing tab shows at start."""

    samplers: dict[str, dict[str, Any]]  # {"tex_slat": {control: value}}
    texture_size: int


@dataclass
class DemoOutput:
    """One finished generation: the GLB (in the session's folder), the conditioning image, the run's info."""

    glb: Path
    image: Image.Image
    info: dict = field(default_factory=dict)


class DemoBackend:
    """The pipelines behind the demo.

    Args:
        pipeline: the image-to-3D pipeline.
        texturing: the texturing pipeline, or None (the texturing tab then says that it is not available).
        texture_size / decimation_target: the export values shown at start (``None``: ``export_glb``'s own).
    """

    def __init__(self, pipeline: ImageTo3DPipeline, texturing: Optional[TexturingPipeline] = None, *,
                 texture_size: Optional[int] = None, decimation_target: Optional[int] = None):
        self.pipeline = pipeline
        self.texturing = texturing
        export_glb = ImageTo3DPipeline.export_glb
        decimation_target = int(_default(export_glb, "decimation_target") if decimation_target is None
                                else decimation_target)
        if decimation_target < 1:
            raise ValueError(f"decimation_target must be >= 1, got {decimation_target}")
        self.defaults = DemoDefaults(
            pipeline_type=pipeline.default_pipeline_type, pipeline_types=tuple(PIPELINE_TYPES),
            samplers={s: {c: pipeline.samplers[s].params[c] for c in SAMPLER_CONTROLS} for s in STAGES},
            decimation_target=decimation_target,
            texture_size=_texture_size(_default(export_glb, "texture_size") if texture_size is None else texture_size))
        self.texturing_defaults = None if texturing is None else TexturingDefaults(
            samplers={s: {c: texturing.samplers[s].params[c] for c in SAMPLER_CONTROLS} for s in TEXTURING_STAGES},
            texture_size=_texture_size(_default(TexturingPipeline.run, "texture_size") if texture_size is None
                                       else texture_size))

    @property
    def has_texturing(self) -> bool:
        return self.texturing is not None

    def preprocess(self, image: Image.Image) -> Image.Image:
        """The conditioning image the pipeline will see (background removed, square crop, premultiplied)."""
        return preprocess_image(image, self.pipeline.background_remover)

    def generate(self, image: Image.Image, out_dir: Union[str, Path], *, seed: int, pipeline_type: str,
                 sampler_params: Mapping[str, Mapping[str, Any]], decimation_target: int, texture_size: int,
                 progress: bool = True) -> DemoOutput:
        """Image → textured GLB ``out_dir/trellis2_<seed>.glb`` (+ its ``.json`` info next to it)."""
        if pipeline_type not in PIPELINE_TYPES:
            raise ValueError(f"pipeline type {pipeline_type!r} is not one of {list(PIPELINE_TYPES)}")
        texture_size = _texture_size(texture_size)
        result: GenerationResult = self.pipeline.run(image, seed=int(seed), pipeline_type=pipeline_type,
                                                     sampler_params=_controls(sampler_params), progress=progress)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        glb = out_dir / f"trellis2_{pipeline_type}_{int(seed)}.glb"
        self.pipeline.export_glb(result, glb, decimation_target=int(decimation_target),
                                 texture_size=int(texture_size), progress=progress)
        glb.with_suffix(".json").write_text(json.dumps(result.info, indent=2, default=str) + "\n")
        return DemoOutput(glb, result.image, result.info)

    def texture(self, mesh: Union[str, Path], image: Image.Image, out_dir: Union[str, Path], *, seed: int,
                sampler_params: Mapping[str, Mapping[str, Any]], texture_size: int,
                progress: bool = True) -> DemoOutput:
        """Mesh file + image → ``out_dir/textured_<mesh name>_<seed>.glb``: the mesh's own geometry and UVs
        with baked PBR textures (+ its ``.json`` info next to it)."""
        if self.texturing is None:
            raise TexturingUnavailableError("this demo was started without a texturing pipeline "
                                            "(the pipeline folder has no texturing_pipeline.json / .yaml)")
        mesh = Path(mesh)
        if mesh.suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(f"{mesh.name}: a mesh must be one of {', '.join(MESH_SUFFIXES)}")
        result: TexturingResult = self.texturing.run(mesh, image, seed=int(seed), texture_size=_texture_size(texture_size),
                                                     sampler_params=_controls(sampler_params), progress=progress)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        glb = out_dir / f"textured_{mesh.stem}_{int(seed)}.glb"
        self.texturing.export_glb(result, glb, progress=progress)
        glb.with_suffix(".json").write_text(json.dumps(result.info, indent=2, default=str) + "\n")
        return DemoOutput(glb, result.image, result.info)


def _controls(sampler_params: Mapping[str, Mapping[str, Any]]) -> dict:
    """Page values as the pipelines take them (gradio sliders give floats)."""
    return {stage: {k: int(v) if k == "steps" else float(v) for k, v in values.items()}
            for stage, values in sampler_params.items()}
