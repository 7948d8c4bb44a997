"""Stages shared by the generation pipelines (image → 3D and mesh texturing): per-stage timing and progress,
model placement (``low_vram``), autocast, flow sampling, latent (de)normalisation, image conditioning and the
material stage (texture flow with the normalised shape latent as ``concat_cond``, then the guided material
decoder)."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Union

import numpy as np
import torch
from PIL import Image
from torch import nn
from tqdm.auto import tqdm

from trellis2.flow.normalization import LatentNormalization
from trellis2.models.conditioners import ImageConditioner
from trellis2.models.scvae import SubdivisionGuide, decode_material_features
from trellis2.pipelines.background import BackgroundRemover
from trellis2.pipelines.preprocess import preprocess_image, read_image
from trellis2.pipelines.spec import SamplerSpec
from trellis2.sparse import SparseTensor

__all__ = ["GenerationError", "StageClock", "FlowStages"]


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

    def _setup(self, normalization: Mapping[str, tuple], conditioner: ImageConditioner,
               background_remover: BackgroundRemover, modules, *, low_vram: bool,
               device: Union[str, torch.device], precision: str) -> None:
        name = type(self).__name__
        for key in ("shape", "tex"):
            if normalization.get(key) is None:
                raise ValueError(f"{name}: normalization lacks {key!r} (mean, std)")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")
        self.device = torch.device(device)
        self.normalization = {k: LatentNormalization(len(v[0]), v[0], v[1], what=f"{name}: {k} normalization")
                              for k, v in normalization.items() if v is not None}
        self.conditioner = conditioner.eval()
        self.background_remover = background_remover
        self.low_vram = bool(low_vram) and self.device.type == "cuda"
        self.precision = precision
        home = torch.device("cpu") if self.low_vram else self.device
        for m in (*modules, self.conditioner):
            m.to(home)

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

    def _sample(self, spec: SamplerSpec, model: nn.Module, noise: Any, cond: torch.Tensor, bar: tqdm,
                **model_kwargs: Any) -> Any:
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

        out = spec.build().sample(model_fn, noise, cond, torch.zeros_like(cond), model_kwargs=model_kwargs,
                                  **spec.params)
        return out.samples

    def _prepare_image(self, image: Union[Image.Image, str, Path], preprocess: bool) -> Image.Image:
        """The conditioning image: read (a path), alpha kept or background removed, cropped, premultiplied."""
        if isinstance(image, (str, Path)):
            image = read_image(image)
        return preprocess_image(image, self.background_remover) if preprocess else image.convert("RGB")

    def _condition(self, image: Image.Image, size: int) -> torch.Tensor:
        img = image.convert("RGB").resize((size, size), Image.Resampling.LANCZOS)
        x = torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
        with self._on_device(self.conditioner):
            return self.conditioner(x.to(self.device)).float()

    def _noise(self, gen: torch.Generator, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen).to(self.device)

    def _material(self, flow: nn.Module, decoder: nn.Module, shape_slat: SparseTensor, cond: torch.Tensor,
                  spec: SamplerSpec, gen: torch.Generator, clock: StageClock, guide: SubdivisionGuide,
                  coords: torch.Tensor) -> dict[str, torch.Tensor]:
        """Stages ``material`` and ``material_decode``: the texture flow from noise with the shape latent
        ``shape_slat`` (denormalised) *normalised* as ``concat_cond``, its output denormalised; the material
        decoder guided by ``guide``, ``·0.5 + 0.5``. Returns uint8 ``base_color`` (N, 3), ``metallic``, ``roughness``,
        ``alpha`` (N, 1) rows for ``coords`` (N, 4), which the guided decode must land on."""
        with clock.stage("material", total=int(spec.params["steps"])) as bar:
            noise = shape_slat.replace(self._noise(gen, shape_slat.num_voxels, flow.out_channels))
            shape_cond = self.normalization["shape"].normalize(shape_slat)
            with self._on_device(flow):
                tex = self._sample(spec, flow, noise, cond, bar, concat_cond=shape_cond)
            tex = self.normalization["tex"].denormalize(tex)
        with clock.stage("material_decode"), self._on_device(decoder) as tdec, self._autocast():
            tout = tdec(tex, guide=guide)
            if not torch.equal(tout.out.coords, coords.to(tout.out.coords.device)):
                raise GenerationError("the material decoder did not land on the shape's voxels")
            attrs = decode_material_features(tout.out.feats)
            u8 = (attrs * 255.0).round().to(torch.uint8).cpu()
        return {"base_color": u8[:, 0:3], "metallic": u8[:, 3:4], "roughness": u8[:, 4:5], "alpha": u8[:, 5:6]}
