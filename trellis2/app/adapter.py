"""The demo's one contact with the pipelines: what the web page may set, and the calls it makes.

:class:`DemoBackend` holds an :class:`~trellis2.pipelines.ImageTo3DPipeline` and, when the folder has
one, a :class:`~trellis2.pipelines.TexturingPipeline`. Every default shown on the page is read from the
parsed pipeline folders (the same ``SamplerSpec`` objects the loaded pipelines use) — their sampler parameters
(the pipeline files', else the official ones), the scales of their LoRA adapters (adapted stages only),
the default pipeline type, the export defaults of
:meth:`~trellis2.pipelines.ImageTo3DPipeline.export_glb` and the texture size of
:meth:`~trellis2.pipelines.TexturingPipeline.run` — so nothing is restated here; the command line may only
replace the export values shown at start (``--texture-size``, ``--decimation-target``).
No gradio in this module: it is plain Python, testable without a web server.
"""

from __future__ import annotations

import inspect
import json
import secrets
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence, Union

from PIL import Image

from trellis2.flow.samplers import MULTI_MODES
from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES
from trellis2.pipelines import (PIPELINE_TYPES, GenerationResult, ImageTo3DPipeline, PipelineSpec, SamplerSpec,
                                TexturingPipeline, TexturingResult, preprocess_image, read_image)
from trellis2.pipelines.release import MODEL_KEYS, STAGES, TEXTURING_MODEL_KEYS, TEXTURING_STAGES
from trellis2.pipelines.spec import model_files
from trellis2.pipelines.stages import ImageInput

__all__ = ["MAX_SEED", "SAMPLER_CONTROLS", "TEXTURE_SIZES", "DemoDefaults", "TexturingDefaults",
           "DemoOutput", "DemoBackend", "TexturingUnavailableError", "PipelinesLoadingError", "random_seed"]

MAX_SEED = 2**31 - 1
SAMPLER_CONTROLS = ("steps", "guidance_strength", "guidance_rescale", "rescale_t")
"""The per-stage sampler parameters the page shows (the guidance interval stays the pipeline's)."""
TEXTURE_SIZES = (256, 512, 1024, 2048, 4096)


class TexturingUnavailableError(RuntimeError):
    """The demo was started without a texturing pipeline."""


class PipelinesLoadingError(RuntimeError):
    """A request came before the pipelines were loaded (with a timeout), or their load failed."""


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
    lora_scales: dict[str, float] = field(default_factory=dict)  # {stage: scale} of the adapted stages


@dataclass(frozen=True)
class TexturingDefaults:
    """What the texturing tab shows at start."""

    samplers: dict[str, dict[str, Any]]  # {"tex_slat": {control: value}}
    texture_size: int


@dataclass
class DemoOutput:
    """One finished generation: the GLB (in the session's folder), the (first) conditioning image, the run's
    info and every view's conditioning image, in the order given."""

    glb: Path
    image: Image.Image
    info: dict = field(default_factory=dict)
    views: list[Image.Image] = field(default_factory=list)


class DemoBackend:
    """The pipelines behind the demo, and the defaults the page shows before they are loaded.

    The page is built from the parsed pipeline folders alone (:meth:`from_specs`), so the server can answer
    while the models load; :meth:`load` then loads them, and every call that needs a pipeline waits for that.

    Args:
        load: returns ``(image-to-3D pipeline, texturing pipeline or None)``; called once, by :meth:`load`.
        samplers: ``{stage: SamplerSpec}`` of the image-to-3D pipeline (its defaults on the page).
        pipeline_type: the pipeline's default type.
        texturing_samplers: the texturing pipeline's ``{"tex_slat": SamplerSpec}``, or None when there is no
            texturing pipeline (the texturing tab then says that it is not available).
        texture_size / decimation_target: the export values shown at start (``None``: ``export_glb``'s own).
        lora_scales: ``{stage: scale}`` of the image-to-3D stages whose flows carry LoRA adapters.
    """

    def __init__(self, load: Callable[[], tuple[ImageTo3DPipeline, Optional[TexturingPipeline]]], *,
                 samplers: Mapping[str, SamplerSpec], pipeline_type: str,
                 texturing_samplers: Optional[Mapping[str, SamplerSpec]] = None,
                 texture_size: Optional[int] = None, decimation_target: Optional[int] = None,
                 lora_scales: Optional[Mapping[str, float]] = None):
        export_glb = ImageTo3DPipeline.export_glb
        decimation_target = int(_default(export_glb, "decimation_target") if decimation_target is None
                                else decimation_target)
        if decimation_target < 1:
            raise ValueError(f"decimation_target must be >= 1, got {decimation_target}")
        self.defaults = DemoDefaults(
            pipeline_type=pipeline_type, pipeline_types=tuple(PIPELINE_TYPES),
            samplers={s: {c: samplers[s].params[c] for c in SAMPLER_CONTROLS} for s in STAGES},
            decimation_target=decimation_target,
            texture_size=_texture_size(_default(export_glb, "texture_size") if texture_size is None else texture_size),
            lora_scales=dict(lora_scales or {}))
        self.texturing_defaults = None if texturing_samplers is None else TexturingDefaults(
            samplers={s: {c: texturing_samplers[s].params[c] for c in SAMPLER_CONTROLS} for s in TEXTURING_STAGES},
            texture_size=_texture_size(_default(TexturingPipeline.run, "texture_size") if texture_size is None
                                       else texture_size))
        self._load = load
        self._load_lock = threading.Lock()
        self._loaded = threading.Event()
        self._load_error: Optional[BaseException] = None
        self._pipeline: Optional[ImageTo3DPipeline] = None
        self._texturing: Optional[TexturingPipeline] = None

    @classmethod
    def from_specs(cls, spec: PipelineSpec, texturing_spec: Optional[PipelineSpec] = None, *,
                   device: str = "cpu", texture_size: Optional[int] = None,
                   decimation_target: Optional[int] = None) -> "DemoBackend":
        """A backend over parsed pipeline folders, not loaded yet; a missing model file fails here, naming it."""
        for key in MODEL_KEYS:
            model_files(spec, key)
        if texturing_spec is not None:
            for key in TEXTURING_MODEL_KEYS:
                model_files(texturing_spec, key)

        def load():
            pipeline = ImageTo3DPipeline.from_spec(spec, device=device)
            texturing = None if texturing_spec is None else TexturingPipeline.from_spec(texturing_spec, device=device)
            return pipeline, texturing

        return cls(load, samplers=spec.samplers, pipeline_type=spec.default_pipeline_type,
                   texturing_samplers=None if texturing_spec is None else texturing_spec.samplers,
                   texture_size=texture_size, decimation_target=decimation_target,
                   lora_scales=spec.adapter_stages())

    @classmethod
    def from_pipelines(cls, pipeline: ImageTo3DPipeline, texturing: Optional[TexturingPipeline] = None, *,
                       texture_size: Optional[int] = None, decimation_target: Optional[int] = None) -> "DemoBackend":
        """A ready backend over pipelines that are loaded already."""
        backend = cls(lambda: (pipeline, texturing), samplers=pipeline.samplers,
                      pipeline_type=pipeline.default_pipeline_type,
                      texturing_samplers=None if texturing is None else texturing.samplers,
                      texture_size=texture_size, decimation_target=decimation_target,
                      lora_scales=pipeline.lora_scales)
        backend.load()
        return backend

    def load(self) -> None:
        """Load the pipelines (the first call does; later ones return). A failure is raised here and kept:
        every later request then reports it."""
        with self._load_lock:
            if self._loaded.is_set():
                return
            try:
                self._pipeline, self._texturing = self._load()
            except BaseException as exc:  # Ctrl-C during the load too: requests must not wait forever
                self._load_error = exc
                raise
            finally:
                self._loaded.set()

    @property
    def is_loaded(self) -> bool:
        return self._loaded.is_set() and self._load_error is None

    def _pipelines(self, timeout: Optional[float] = None) -> tuple[ImageTo3DPipeline, Optional[TexturingPipeline]]:
        """The loaded pipelines, waiting for :meth:`load` (up to ``timeout`` seconds; None: as long as it takes)."""
        if not self._loaded.wait(timeout):
            raise PipelinesLoadingError("the models are still loading; try again in a moment")
        if self._load_error is not None:
            raise PipelinesLoadingError(f"the pipelines failed to load: {type(self._load_error).__name__}: "
                                        f"{self._load_error}") from self._load_error
        return self._pipeline, self._texturing

    @property
    def pipeline(self) -> ImageTo3DPipeline:
        return self._pipelines()[0]

    @property
    def texturing(self) -> Optional[TexturingPipeline]:
        return self._pipelines()[1]

    @property
    def has_texturing(self) -> bool:
        return self.texturing_defaults is not None

    def preprocess(self, image: Image.Image) -> Image.Image:
        """The conditioning image the pipeline will see (background removed, square crop, premultiplied)."""
        return preprocess_image(image, self.pipeline.background_remover)

    def preprocess_views(self, images: Sequence[ImageInput]) -> list[Image.Image]:
        """:meth:`preprocess` of each view (a path is read first, an unreadable file naming itself)."""
        return [self.preprocess(read_image(im) if isinstance(im, (str, Path)) else im) for im in images]

    def generate(self, image: Union[ImageInput, Sequence[ImageInput]], out_dir: Union[str, Path], *, seed: int,
                 pipeline_type: str, sampler_params: Mapping[str, Mapping[str, Any]], decimation_target: int,
                 texture_size: int, lora_scale: Optional[Mapping[str, float]] = None,
                 multi_image: Optional[str] = None, progress: bool = True) -> DemoOutput:
        """Image, or several views of one object, → textured GLB ``out_dir/trellis2_<seed>.glb`` (+ its
        ``.json`` info next to it); ``lora_scale``: ``{stage: scale}`` for adapted stages (kept for later calls
        until changed); ``multi_image``: how several views condition (one of ``MULTI_MODES``; None: the
        pipeline's default)."""
        if pipeline_type not in PIPELINE_TYPES:
            raise ValueError(f"pipeline type {pipeline_type!r} is not one of {list(PIPELINE_TYPES)}")
        texture_size = _texture_size(texture_size)
        multi_image = _multi_mode(multi_image)
        pipeline = self.pipeline
        for stage, scale in (lora_scale or {}).items():
            pipeline.set_lora_scale(stage, float(scale))
        result: GenerationResult = pipeline.run(image, seed=int(seed), pipeline_type=pipeline_type,
                                                sampler_params=_controls(sampler_params), multi_image=multi_image,
                                                progress=progress)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        glb = out_dir / f"trellis2_{pipeline_type}_{int(seed)}.glb"
        pipeline.export_glb(result, glb, decimation_target=int(decimation_target), texture_size=int(texture_size),
                            progress=progress)
        glb.with_suffix(".json").write_text(json.dumps(result.info, indent=2, default=str) + "\n")
        return DemoOutput(glb, result.image, result.info, list(result.views))

    def texture(self, mesh: Union[str, Path], image: Union[ImageInput, Sequence[ImageInput]],
                out_dir: Union[str, Path], *, seed: int, sampler_params: Mapping[str, Mapping[str, Any]],
                texture_size: int, multi_image: Optional[str] = None, progress: bool = True) -> DemoOutput:
        """Mesh file + image (or several views) → ``out_dir/textured_<mesh name>_<seed>.glb``: the mesh's own
        geometry and UVs with baked PBR textures (+ its ``.json`` info next to it)."""
        if not self.has_texturing:
            raise TexturingUnavailableError("this demo was started without a texturing pipeline "
                                            "(the pipeline folder has no texturing_pipeline.json / .yaml)")
        mesh = Path(mesh)
        if mesh.suffix.lower() not in SUPPORTED_SUFFIXES:
            raise ValueError(f"{mesh.name}: a mesh must be one of {', '.join(SUPPORTED_SUFFIXES)}")
        multi_image = _multi_mode(multi_image)
        texturing = self.texturing
        result: TexturingResult = texturing.run(mesh, image, seed=int(seed), texture_size=_texture_size(texture_size),
                                                sampler_params=_controls(sampler_params), multi_image=multi_image,
                                                progress=progress)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        glb = out_dir / f"textured_{mesh.stem}_{int(seed)}.glb"
        texturing.export_glb(result, glb, progress=progress)
        glb.with_suffix(".json").write_text(json.dumps(result.info, indent=2, default=str) + "\n")
        return DemoOutput(glb, result.image, result.info, list(result.views))


def _multi_mode(mode: Optional[str]) -> Optional[str]:
    if mode is not None and mode not in MULTI_MODES:
        raise ValueError(f"multi_image must be one of {list(MULTI_MODES)}, got {mode!r}")
    return mode


def _controls(sampler_params: Mapping[str, Mapping[str, Any]]) -> dict:
    """Page values as the pipelines take them (gradio sliders give floats)."""
    return {stage: {k: int(v) if k == "steps" else float(v) for k, v in values.items()}
            for stage, values in sampler_params.items()}
