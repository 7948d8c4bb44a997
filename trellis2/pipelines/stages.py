"""Stages shared by the generation pipelines (image → 3D and mesh texturing): per-stage timing and progress,
model placement (``low_vram``), autocast, flow sampling, latent (de)normalisation, image conditioning and the
material stage (texture flow with the normalised shape latent as ``concat_cond``, then the guided material
decoder).

Several images of one object condition every flow stage together: each image is preprocessed and encoded on
its own, and the stage's sampler combines the conditions as its multi-image mode says
(:func:`multi_image_modes`; ``stochastic`` or ``multidiffusion``, see :mod:`trellis2.flow.samplers`)."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from PIL import Image
from torch import nn
from tqdm.auto import tqdm

from trellis2.flow.normalization import LatentNormalization
from trellis2.flow.samplers import DEFAULT_MULTI_MODE, MULTI_MODES
from trellis2.models.adapters import adapter_scale, has_adapter, set_adapter_scale
from trellis2.models.conditioners import ImageConditioner
from trellis2.models.scvae import SubdivisionGuide, decode_material_features
from trellis2.pipelines.background import BackgroundRemover
from trellis2.pipelines.preprocess import preprocess_image, read_image
from trellis2.pipelines.release import STAGE_FLOW_MODELS
from trellis2.pipelines.spec import SamplerSpec
from trellis2.sparse import SparseTensor

__all__ = ["GenerationError", "StageClock", "FlowStages", "multi_image_modes", "ImageInput"]

ImageInput = Union[Image.Image, str, Path]


def multi_image_modes(value: Union[None, str, Mapping[str, Optional[str]]], stages: Sequence[str]) -> dict[str, str]:
    """The multi-image mode of each of ``stages``. ``value``: None (the default, ``stochastic``, everywhere), a
    mode for every stage, or a mapping ``{"mode": for every stage, <stage>: for that one}`` whose None values
    fall back to ``mode``, then to the default."""
    if value is None or isinstance(value, str):
        value = {"mode": value}
    unknown = sorted(set(value) - {"mode", *stages})
    if unknown:
        raise ValueError(f"multi_image: unknown key(s) {unknown}; known: mode, {', '.join(stages)}")
    default = value.get("mode") or DEFAULT_MULTI_MODE
    modes = {s: value.get(s) or default for s in stages}
    for key, mode in {"mode": default, **modes}.items():
        if mode not in MULTI_MODES:
            raise ValueError(f"multi_image.{key}: {mode!r} is not one of {list(MULTI_MODES)}")
    return modes


class GenerationError(RuntimeError):
    """A generation could not finish (e.g. the decoded shape has no faces)."""


class StageClock:
    """Wall time and a tqdm bar per stage."""

    def __init__(self, device: torch.device, progress: bool):
        self.device, self.progress, self.timings = device, progress, {}

    @contextlib.contextmanager
    def stage(self, name: str, total: int = 1) -> Iterator[tqdm]:
        bar = tqdm(total=total, desc=name, disable=not self.progress, leave=False)
        t0 = time.perf_counter()
        try:
            yield bar
        finally:
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.timings[name] = round(time.perf_counter() - t0, 4)
            bar.update(bar.total - bar.n)
            bar.close()


class FlowStages:
    """What both pipelines do the same way. Subclasses set their models and samplers and call
    :meth:`_setup` for the rest.

    ``normalization``: ``{"shape": (mean, std), "tex": (mean, std)}`` of the latents; ``low_vram`` (CUDA
    only): each model is moved to the GPU for its stage only; ``precision``: ``fp32`` or ``bf16``
    (autocast on CUDA).
    """

    samplers: dict[str, SamplerSpec]
    models: dict[str, nn.Module]

    def _adapted(self, stage: str) -> list[nn.Module]:
        return [self.models[k] for k in STAGE_FLOW_MODELS.get(stage, ()) if k in self.models
                and has_adapter(self.models[k])]

    @property
    def lora_scales(self) -> dict[str, float]:
        """``{stage: scale}`` of the stages whose flow models carry LoRA adapters (none: ``{}``)."""
        return {s: max(adapter_scale(m) for m in self._adapted(s)) for s in STAGE_FLOW_MODELS if self._adapted(s)}

    def set_lora_scale(self, stage: str, scale: float) -> None:
        """Scale the adapters of ``stage``'s flow models (``scale · alpha / r``; 0: exactly the base models)."""
        adapted = self._adapted(stage)
        if not adapted:
            have = f"the adapted stages: {', '.join(self.lora_scales)}" if self.lora_scales else "no adapters"
            raise ValueError(f"lora_scale.{stage}: no adapter on this stage (this pipeline has {have})")
        for module in adapted:
            set_adapter_scale(module, scale)

    def _setup(self, normalization: Mapping[str, tuple], conditioner: ImageConditioner,
               background_remover: BackgroundRemover, modules, *, low_vram: bool,
               device: Union[str, torch.device], precision: str) -> None:
        name = type(self).__name__
        for key in ("shape", "tex"):
            if normalization.get(key) is None:
                raise ValueError(f"{name}: normalization lacks {key!r} (mean, std)")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")
        self.normalization = {k: LatentNormalization(len(v[0]), v[0], v[1], what=f"{name}: {k} normalization")
                              for k, v in normalization.items() if v is not None}
        self.conditioner = conditioner.eval()
        self.background_remover = background_remover
        self.precision = precision
        self._modules = list(modules)
        self._low_vram_requested = bool(low_vram)
        self.to(device)

    def to(self, device: Union[str, torch.device]):
        """Run on ``device`` from now on: every model, the conditioner and the background remover move there
        (with ``low_vram`` on CUDA they stay on the CPU and each moves to the GPU for its own stage only).
        Returns the pipeline."""
        self.device = torch.device(device)
        self.low_vram = self._low_vram_requested and self.device.type == "cuda"
        home = torch.device("cpu") if self.low_vram else self.device
        for m in (*self._modules, self.conditioner):
            m.to(home)
        self.background_remover.to(home)
        return self

    def cuda(self, device: Union[None, int, str, torch.device] = None):
        """``to`` the current CUDA device (or CUDA device ``device``)."""
        if device is None:
            return self.to("cuda")
        return self.to(torch.device("cuda", device) if isinstance(device, int) else device)

    def cpu(self):
        return self.to("cpu")

    @contextlib.contextmanager
    def _on_device(self, module: nn.Module) -> Iterator[nn.Module]:
        if not self.low_vram:
            yield module
            return
        module.to(self.device)
        try:
            yield module
        finally:
            module.to("cpu")
            torch.cuda.empty_cache()

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16,
                              enabled=self.precision == "bf16" and self.device.type == "cuda")

    def sampler_for(self, stage: str, overrides: Optional[Mapping[str, Any]] = None) -> SamplerSpec:
        return self.samplers[stage].with_overrides(overrides, where=f"{stage} sampler override")

    def _sample(self, spec: SamplerSpec, model: nn.Module, noise: Any, cond: list[torch.Tensor], bar: tqdm,
                multi_mode: str, **model_kwargs: Any) -> Any:
        """Sample one stage conditioned on the images' tokens ``cond`` (one tensor per image)."""
        last = {"t": None}

        def model_fn(x, t, c, **kw):
            tv = float(t.reshape(-1)[0])
            if last["t"] != tv:
                last["t"] = tv
                if bar.n < bar.total:
                    bar.update(1)
            with self._autocast():
                out = model(x, t, c, **kw)
            return out.float() if isinstance(out, torch.Tensor) else out.replace(out.feats.float())

        out = spec.build().sample(model_fn, noise, list(cond), torch.zeros_like(cond[0]), model_kwargs=model_kwargs,
                                  multi_mode=multi_mode, **spec.params)
        return out.samples

    def _prepare_images(self, image: Union[ImageInput, Sequence[ImageInput]], preprocess: bool) -> list[Image.Image]:
        """The conditioning images of one image or a list of views of one object: each read (a path), alpha
        kept or background removed, cropped, premultiplied."""
        images = list(image) if isinstance(image, (list, tuple)) else [image]
        if not images:
            raise ValueError("image: an empty list of images")
        out = []
        remover = self.background_remover
        if self.low_vram and preprocess:
            remover.to(self.device)
        try:
            for im in images:
                if isinstance(im, (str, Path)):
                    im = read_image(im)
                out.append(preprocess_image(im, remover) if preprocess else im.convert("RGB"))
        finally:
            if self.low_vram and preprocess:
                remover.to("cpu")
        return out

    def _condition(self, images: Sequence[Image.Image], size: int) -> list[torch.Tensor]:
        """The conditioner's tokens (1, L, C) of each image at ``size`` (one forward per image, so one image
        gives the same tokens alone as among others)."""
        conds = []
        with self._on_device(self.conditioner):
            for image in images:
                img = image.convert("RGB").resize((size, size), Image.Resampling.LANCZOS)
                x = torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
                conds.append(self.conditioner(x.to(self.device)).float())
        return conds

    def _noise(self, gen: torch.Generator, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen).to(self.device)

    def _material(self, flow: nn.Module, decoder: nn.Module, shape_slat: SparseTensor, cond: list[torch.Tensor],
                  spec: SamplerSpec, multi_mode: str, gen: torch.Generator, clock: StageClock, guide: SubdivisionGuide,
                  coords: torch.Tensor) -> tuple[dict[str, torch.Tensor], SparseTensor]:
        """Stages ``material`` and ``material_decode``: the texture flow from noise with the shape latent
        ``shape_slat`` (denormalised) *normalised* as ``concat_cond``, its output denormalised; the material
        decoder guided by ``guide``, ``·0.5 + 0.5``. Returns uint8 ``base_color`` (N, 3), ``metallic``, ``roughness``,
        ``alpha`` (N, 1) rows for ``coords`` (N, 4), which the guided decode must land on, and the (denormalised)
        texture latent."""
        with clock.stage("material", total=int(spec.params["steps"])) as bar:
            noise = shape_slat.replace(self._noise(gen, shape_slat.num_voxels, flow.out_channels))
            shape_cond = self.normalization["shape"].normalize(shape_slat)
            with self._on_device(flow):
                tex = self._sample(spec, flow, noise, cond, bar, multi_mode, concat_cond=shape_cond)
            tex = self.normalization["tex"].denormalize(tex)
        with clock.stage("material_decode"), self._on_device(decoder) as tdec, self._autocast():
            tout = tdec(tex, guide=guide)
            if not torch.equal(tout.out.coords, coords.to(tout.out.coords.device)):
                raise GenerationError("the material decoder did not land on the shape's voxels")
            attrs = decode_material_features(tout.out.feats)
            u8 = (attrs * 255.0).round().to(torch.uint8).cpu()
        attrs = {"base_color": u8[:, 0:3], "metallic": u8[:, 3:4], "roughness": u8[:, 4:5], "alpha": u8[:, 5:6]}
        return attrs, tex
