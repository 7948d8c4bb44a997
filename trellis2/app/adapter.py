"""The demo's one contact with the pipelines: what the web page may set, and the calls it makes.

:class:`DemoBackend` wraps a loaded :class:`~trellis2.pipelines.ImageTo3DPipeline` (and, when there is one,
a texturing pipeline). Every default shown on the page is read from the pipeline itself — its sampler
parameters (the pipeline folder's, else the official ones), its default pipeline type and the export
defaults of :meth:`~trellis2.pipelines.ImageTo3DPipeline.export_glb` — so nothing is restated here; the
command line may only replace the two export values shown at start (``--texture-size``,
``--decimation-target``). No gradio in this module: it is plain Python, testable without a web server.
"""

from __future__ import annotations

import inspect
import json
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Union

from PIL import Image

from trellis2.pipelines import PIPELINE_TYPES, GenerationResult, ImageTo3DPipeline, preprocess_image
from trellis2.pipelines.release import STAGES

__all__ = ["MAX_SEED", "SAMPLER_CONTROLS", "TEXTURE_SIZES", "DemoDefaults", "DemoOutput", "DemoBackend",
           "TexturingUnavailableError", "random_seed"]

MAX_SEED = 2**31 - 1
SAMPLER_CONTROLS = ("steps", "guidance_strength", "guidance_rescale", "rescale_t")
"""The per-stage sampler parameters the page shows (the guidance interval stays the pipeline's)."""
TEXTURE_SIZES = (256, 512, 1024, 2048, 4096)


class TexturingUnavailableError(RuntimeError):
    """The demo was started without a texturing pipeline."""


def random_seed() -> int:
    return secrets.randbelow(MAX_SEED + 1)


def _export_default(name: str) -> Any:
    return inspect.signature(ImageTo3DPipeline.export_glb).parameters[name].default


@dataclass(frozen=True)
class DemoDefaults:
    """What the page shows before the user changes anything."""

    pipeline_type: str
    pipeline_types: tuple[str, ...]
    samplers: dict[str, dict[str, Any]]  # {stage: {control: value}} for SAMPLER_CONTROLS
    decimation_target: int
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
        texturing: an optional texturing pipeline (``run(mesh, image, seed=...)``, ``export_glb(result, path)``);
            without one the texturing tab says so.
        texture_size / decimation_target: the export values shown at start (``None``: ``export_glb``'s own).
    """

    def __init__(self, pipeline: ImageTo3DPipeline, texturing: Any = None, *, texture_size: Optional[int] = None,
                 decimation_target: Optional[int] = None):
        self.pipeline = pipeline
        self.texturing = texturing
        texture_size = int(_export_default("texture_size") if texture_size is None else texture_size)
        if texture_size not in TEXTURE_SIZES:
            raise ValueError(f"texture_size must be one of {list(TEXTURE_SIZES)}, got {texture_size}")
        decimation_target = int(_export_default("decimation_target") if decimation_target is None
                                else decimation_target)
        if decimation_target < 1:
            raise ValueError(f"decimation_target must be >= 1, got {decimation_target}")
        self.defaults = DemoDefaults(
            pipeline_type=pipeline.default_pipeline_type, pipeline_types=tuple(PIPELINE_TYPES),
            samplers={s: {c: pipeline.samplers[s].params[c] for c in SAMPLER_CONTROLS} for s in STAGES},
            decimation_target=decimation_target, texture_size=texture_size)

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
        if int(texture_size) not in TEXTURE_SIZES:
            raise ValueError(f"texture size must be one of {list(TEXTURE_SIZES)}, got {texture_size}")
        params = {stage: {k: _control_value(k, v) for k, v in values.items()}
                  for stage, values in sampler_params.items()}
        result: GenerationResult = self.pipeline.run(image, seed=int(seed), pipeline_type=pipeline_type,
                                                     sampler_params=params, progress=progress)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        glb = out_dir / f"trellis2_{pipeline_type}_{int(seed)}.glb"
        self.pipeline.export_glb(result, glb, decimation_target=int(decimation_target),
                                 texture_size=int(texture_size), progress=progress)
        glb.with_suffix(".json").write_text(json.dumps(result.info, indent=2, default=str) + "\n")
        return DemoOutput(glb, result.image, result.info)

    def texture(self, mesh: Union[str, Path], image: Image.Image, out_dir: Union[str, Path], *, seed: int,
                **kwargs: Any) -> DemoOutput:
        """Mesh + image → a textured GLB ``out_dir/textured_<seed>.glb`` through the texturing pipeline."""
        if self.texturing is None:
            raise TexturingUnavailableError("this demo was started without a texturing pipeline")
        result = self.texturing.run(mesh, image, seed=int(seed), **kwargs)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        glb = out_dir / f"textured_{int(seed)}.glb"
        self.texturing.export_glb(result, glb)
        info = dict(getattr(result, "info", {}) or {})
        return DemoOutput(glb, getattr(result, "image", image), info)


def _control_value(name: str, value: Any) -> Any:
    return int(value) if name == "steps" else float(value)
