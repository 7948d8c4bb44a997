"""Image → textured 3D asset: the TRELLIS.2 image-to-3D pipeline.

Stages (the official ``Trellis2ImageTo3DPipeline.run``):

1. **preprocess** — keep a real alpha, otherwise remove the background; square crop around ``alpha > 0.8``;
   premultiply (:func:`~trellis2.pipelines.preprocess.preprocess_image`).
2. **condition** — image tokens at the conditioner's ``image_size`` (512 for the release) and at twice that
   (1024) for the 1024-grid models; the null condition is ``zeros_like``.
3. **sparse_structure** — SS flow from noise [1, 8, 16³], SS decoder → 64³ occupancy ``logit > 0``; the ``512``
   and cascade types max-pool it to 32³ (``max_pool3d(2) > 0.5``), ``1024`` keeps 64³. With random weights the
   occupancy can be empty: then the ``ss_fallback_topk`` largest logits are kept instead (reported in
   ``info["fallbacks"]``), so every stage gets at least one token.
4. **shape** — the shape flow (512 model; the 1024 model for type ``1024``) on those coords, denormalised.
5. **cascade** (``1024_cascade``, ``1536_cascade``) — the shape decoder's subdivisions of that latent (all its
   up blocks: ×16, 512³ for the release) are re-quantised to the R/16 grid with ``((c + 0.5) / 512 · R/16)``
   and made unique; for 1536 the resolution is lowered by 128 while the tokens are ≥ ``max_num_tokens``
   (49,152), down to 1024. Fresh noise, the 1024 shape model and the 1024 condition (1536 reuses those
   weights through RoPE).
6. **shape_decode** — the shape decoder at R → O-Voxel (dual vertices, flags, split weights) and the
   subdivision guide.
7. **material** — the texture flow (512 model for ``512``, else 1024) with the *normalised* shape latent as
   ``concat_cond``, denormalised; **material_decode** — the material decoder guided by the shape
   subdivisions, ``·0.5 + 0.5`` → base colour, metallic, roughness, alpha on the O-Voxel.
8. **mesh** — the oriented dual mesh with small holes filled (:func:`~trellis2.ovoxel.postprocess.fill_holes`);
   :meth:`ImageTo3DPipeline.export_glb` simplifies to a face budget and bakes PBR textures
   (:func:`trellis2.ovoxel.ovoxel_to_glb`).

Several images of one object (``run([a, b, ...])``) condition every flow stage together: each is
preprocessed and encoded alone, and each stage combines them as its multi-image mode says
(``multi_image=``: ``stochastic``, the default, one image per sampler step in turn; or ``multidiffusion``, the
mean of the per-image velocities; see :mod:`trellis2.flow.samplers`). One image is the single-image run.

Every noise tensor is drawn from one CPU generator seeded with ``seed``, so a run is reproducible. With
``low_vram`` on CUDA each model is moved to the GPU for its own stage only. Each stage shows a tqdm bar
and is timed (``info["timings_s"]``).

The official calling convention works too (as its example scripts write it): ``from_pretrained`` takes a
Hugging Face repo id found in the local cache (:mod:`trellis2.pipelines.hub`), ``cuda()`` / ``to(device)``
return the pipeline, and ``run`` with the official keywords (``num_samples``, ``<stage>_sampler_params``,
``preprocess_image``, ``return_latent``), or :class:`Trellis2ImageTo3DPipeline`'s ``run`` always, returns a
list of results whose fields include those of the official ``MeshWithVoxel`` that its export reads. What still
differs is listed in ``docs/differences.md`` ("Python API").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn
from tqdm.auto import tqdm

from trellis2.models.conditioners import ImageConditioner
from trellis2.models.scvae.mesh import decoded_ovoxels
from trellis2.ovoxel import OVoxel, ovoxel_to_glb, ovoxel_to_mesh
from trellis2.pipelines.background import BackgroundRemover
from trellis2.ovoxel.postprocess import DEFAULT_MAX_HOLE_PERIMETER, fill_holes
from trellis2.pipelines.release import (CASCADE_STEP, MAX_NUM_TOKENS, MODEL_KEYS, OFFICIAL_RUN_SEED, PBR_ATTR_LAYOUT,
                                        PIPELINE_TYPES, STAGES)
from trellis2.pipelines.spec import PipelineSpec, SamplerSpec, load_pipeline_models, read_pipeline_spec
from trellis2.pipelines.stages import FlowStages, GenerationError, ImageInput, StageClock, multi_image_modes
from trellis2.sparse import SparseTensor, sparse_cat

__all__ = ["GenerationError", "GenerationResult", "ImageTo3DPipeline", "Trellis2ImageTo3DPipeline", "requantize_coords",
           "DEFAULT_SS_FALLBACK_TOPK"]

DEFAULT_SS_FALLBACK_TOPK = 64


@dataclass
class GenerationResult:
    """``ovoxel``: the textured O-Voxel; ``vertices``/``faces``: its hole-filled mesh (world units, Z-up);
    ``image``: the preprocessed conditioning image (the first, of several views); ``info``: types, seed,
    samplers, multi-image modes, token counts, timings; ``views``: every preprocessed conditioning image."""

    ovoxel: OVoxel
    vertices: torch.Tensor
    faces: torch.Tensor
    image: Image.Image
    info: dict = field(default_factory=dict)
    views: list[Image.Image] = field(default_factory=list)

    # the fields of the official ``MeshWithVoxel`` that its example scripts read
    @property
    def coords(self) -> torch.Tensor:
        """(N, 3) voxel indices of the O-Voxel."""
        return self.ovoxel.coords

    @property
    def attrs(self) -> torch.Tensor:
        """(N, 6) float PBR attributes in [0, 1], channels as :attr:`layout`."""
        a = self.ovoxel.attrs
        return torch.cat([a[k] for k in PBR_ATTR_LAYOUT], 1).float() / 255.0

    @property
    def layout(self) -> dict[str, slice]:
        return dict(PBR_ATTR_LAYOUT)

    @property
    def voxel_size(self) -> float:
        """The voxels' edge (1/R: the generated O-Voxel spans the unit cube)."""
        return float(self.ovoxel.voxel_size[0])

    @property
    def origin(self) -> torch.Tensor:
        """(3,) the grid's lower corner (−0.5 on every axis for a generated O-Voxel)."""
        return self.ovoxel.aabb[0]

    def simplify(self, target_faces: int) -> None:
        """Reduce the mesh to at most ``target_faces`` faces in place (quadric decimation); the O-Voxel, whose
        attributes the export samples, is unchanged."""
        if self.faces.shape[0] <= int(target_faces):
            return
        import fast_simplification

        v, f = fast_simplification.simplify(self.vertices.detach().cpu().numpy().astype("float32"),
                                            self.faces.cpu().numpy().astype("int64"),
                                            target_reduction=1.0 - int(target_faces) / self.faces.shape[0])
        self.vertices = torch.from_numpy(v).to(self.vertices.dtype)
        self.faces = torch.from_numpy(f.astype("int64")).to(self.faces.dtype)
        self.info.setdefault("mesh", {})["simplified_faces"] = int(self.faces.shape[0])


def requantize_coords(coords: torch.Tensor, fine_resolution: int, grid: int) -> torch.Tensor:
    """Unique cells of the ``grid``³ lattice holding voxels ``coords`` (N, 3) of a ``fine_resolution``³ grid:
    ``((c + 0.5) / fine_resolution · grid).int()`` (the official cascade quantisation)."""
    q = ((coords.to(torch.float32) + 0.5) / float(fine_resolution) * float(grid)).to(torch.int32)
    return torch.unique(q, dim=0)


class ImageTo3DPipeline(FlowStages):
    """The image-to-3D pipeline over the eight models of :data:`~trellis2.pipelines.release.MODEL_KEYS`.

    Args:
        models: ``{key: module}`` for every key of ``MODEL_KEYS`` (the two 512/1024 texture/shape flows may
            be the same module).
        samplers: ``{stage: SamplerSpec}`` for the stages ``sparse_structure``, ``shape_slat``, ``tex_slat``.
        normalization: ``{"shape": (mean, std), "tex": (mean, std)}`` of the latents (32 values each).
        conditioner: the image conditioner (DINOv3 for the release).
        background_remover: used for images without a real alpha.
        default_pipeline_type: one of ``512``, ``1024``, ``1024_cascade``, ``1536_cascade``.
        low_vram: on CUDA, keep models on the CPU and move each to the GPU for its stage only.
        device: where to run.
        max_num_tokens: the 1536 cascade's token cap.
        ss_fallback_topk: occupancy cells kept (largest logits) when none is > 0.
        max_decoded_voxels: optional voxel budget of the unguided shape decode (raises when exceeded).
        precision: ``fp32`` or ``bf16`` (autocast on CUDA; the release runs its flows in bf16 autocast).
    """

    def __init__(self, models: Mapping[str, nn.Module], samplers: Mapping[str, SamplerSpec],
                 normalization: Mapping[str, tuple], conditioner: ImageConditioner,
                 background_remover: BackgroundRemover, *, default_pipeline_type: str = "1024_cascade",
                 low_vram: bool = True, device: Union[str, torch.device] = "cpu",
                 max_num_tokens: int = MAX_NUM_TOKENS, ss_fallback_topk: int = DEFAULT_SS_FALLBACK_TOPK,
                 max_decoded_voxels: Optional[int] = None, precision: str = "fp32",
                 max_hole_perimeter: float = DEFAULT_MAX_HOLE_PERIMETER):
        missing = [k for k in MODEL_KEYS if k not in models]
        if missing:
            raise ValueError(f"ImageTo3DPipeline: models lacks {missing}")
        missing = [s for s in STAGES if s not in samplers]
        if missing:
            raise ValueError(f"ImageTo3DPipeline: samplers lacks {missing}")
        if default_pipeline_type not in PIPELINE_TYPES:
            raise ValueError(f"pipeline type {default_pipeline_type!r} is not one of {list(PIPELINE_TYPES)}")
        self.models = {k: models[k].eval() for k in MODEL_KEYS}
        self.samplers = dict(samplers)
        self.default_pipeline_type = default_pipeline_type
        self.max_num_tokens = int(max_num_tokens)
        self.ss_fallback_topk = max(1, int(ss_fallback_topk))
        self.max_decoded_voxels = max_decoded_voxels
        self.max_hole_perimeter = float(max_hole_perimeter)
        self._setup(normalization, conditioner, background_remover, self.models.values(), low_vram=low_vram,
                    device=device, precision=precision)

    # -- loading -------------------------------------------------------------------------------------
    @classmethod
    def from_spec(cls, spec: PipelineSpec, *, device: Union[str, torch.device] = "cpu",
                  background_remover: Any = None, low_vram: Optional[bool] = None,
                  lora_scale: Optional[Mapping[str, Optional[float]]] = None, **kwargs: Any) -> "ImageTo3DPipeline":
        """Load every model, the conditioner and the background remover of a parsed pipeline folder, with the
        folder's LoRA adapters on; ``lora_scale`` (``{stage: scale}``) overrides their scales (0: the base)."""
        models = load_pipeline_models(spec, lora_scale=lora_scale)
        conditioner = spec.build_conditioner()
        remover = spec.build_remover(background_remover)
        return cls(models, spec.samplers, spec.normalization, conditioner, remover,
                   default_pipeline_type=spec.default_pipeline_type,
                   low_vram=spec.low_vram if low_vram is None else low_vram, device=device, **kwargs)

    @classmethod
    def from_pretrained(cls, path: Union[str, Path], **kwargs: Any) -> "ImageTo3DPipeline":
        """A pipeline folder in the official layout (``pipeline.json`` + ``ckpts/``), trellis2's own
        (``pipeline.yaml`` + exported modules, optionally over a ``base`` folder and with ``adapters``) or a
        mix (see :mod:`trellis2.pipelines.spec`); ``kwargs`` as :meth:`from_spec`'s (``lora_scale`` too)."""
        return cls.from_spec(read_pipeline_spec(path), **kwargs)

    # -- the run -------------------------------------------------------------------------------------
    @torch.no_grad()
    def run(self, image: Union[ImageInput, Sequence[ImageInput]], *, pipeline_type: Optional[str] = None,
            seed: Optional[int] = None, sampler_params: Optional[Mapping[str, Mapping[str, Any]]] = None,
            preprocess: Optional[bool] = None, max_num_tokens: Optional[int] = None, progress: bool = True,
            multi_image: Union[None, str, Mapping[str, Optional[str]]] = None, num_samples: Optional[int] = None,
            sparse_structure_sampler_params: Optional[Mapping[str, Any]] = None,
            shape_slat_sampler_params: Optional[Mapping[str, Any]] = None,
            tex_slat_sampler_params: Optional[Mapping[str, Any]] = None, preprocess_image: Optional[bool] = None,
            return_latent: Optional[bool] = None) -> Any:
        """Generate the textured O-Voxel of ``image`` (a PIL image or a file path), or of one object from a
        list of its views.

        trellis2's call returns one :class:`GenerationResult` (seed 0 unless given): ``sampler_params``:
        per-stage overrides ``{stage: {steps, guidance_strength, ...}}`` of the pipeline's samplers;
        ``preprocess=False`` takes ``image`` as the finished conditioning image; ``multi_image``: how several
        views condition the stages, one mode for all (``stochastic`` or ``multidiffusion``) or ``{"mode": ...,
        <stage>: ...}`` (see :func:`~trellis2.pipelines.stages.multi_image_modes`).

        The official call: any of the official keywords ``num_samples``, ``sparse_structure_sampler_params``,
        ``shape_slat_sampler_params``, ``tex_slat_sampler_params``, ``preprocess_image``, ``return_latent``
        gives the official return convention instead: a **list** of ``num_samples`` (1) results, sample *i*
        with seed ``seed + i`` (``seed`` 42 unless given, as the official run), each exactly the single-result
        run of that seed; with ``return_latent=True`` ``(results, (shape_slat, tex_slat, resolution))``, the
        denormalised latents batched over the samples (sample *i* is batch entry *i*; ``resolution`` is a list
        when the 1536 cascade lowered the samples differently). :class:`Trellis2ImageTo3DPipeline` always
        uses it, so the official ``pipeline.run(image)[0]`` works. The official and trellis2 spellings of the
        sampler overrides (``<stage>_sampler_params`` / ``sampler_params``) and of preprocessing
        (``preprocess_image`` / ``preprocess``) cannot be mixed in one call.
        """
        official = {"num_samples": num_samples, "sparse_structure_sampler_params": sparse_structure_sampler_params,
                    "shape_slat_sampler_params": shape_slat_sampler_params,
                    "tex_slat_sampler_params": tex_slat_sampler_params, "preprocess_image": preprocess_image,
                    "return_latent": return_latent}
        given = sorted(k for k, v in official.items() if v is not None)
        per_stage = {s: official[f"{s}_sampler_params"] for s in STAGES if official[f"{s}_sampler_params"] is not None}
        if per_stage and sampler_params is not None:
            raise ValueError(f"run: give sampler overrides as sampler_params or as {sorted(per_stage)}'s official "
                             f"<stage>_sampler_params, not both")
        if preprocess_image is not None and preprocess is not None:
            raise ValueError("run: give preprocess (trellis2) or preprocess_image (official), not both")
        n = 1 if num_samples is None else int(num_samples)
        if n < 1:
            raise ValueError(f"run: num_samples must be >= 1, got {num_samples}")
        if seed is None:
            seed = OFFICIAL_RUN_SEED if given else 0
        pre = preprocess if preprocess is not None else (True if preprocess_image is None else bool(preprocess_image))
        samples = self._run_samples(image, n, int(seed), pipeline_type, sampler_params if not per_stage else per_stage,
                                    pre, max_num_tokens, progress, multi_image)
        results = [r for r, _, _ in samples]
        if not given:
            return results[0]
        if not return_latent:
            return results
        resolutions = [r.info["resolution"] for r in results]
        latents = (sparse_cat([s for _, s, _ in samples]), sparse_cat([t for _, _, t in samples]),
                   resolutions[0] if len(set(resolutions)) == 1 else resolutions)
        return results, latents

    def _run_samples(self, image: Union[ImageInput, Sequence[ImageInput]], num_samples: int, seed: int,
                     pipeline_type: Optional[str], sampler_params: Optional[Mapping[str, Mapping[str, Any]]],
                     preprocess: bool, max_num_tokens: Optional[int], progress: bool,
                     multi_image: Union[None, str, Mapping[str, Optional[str]]],
                     ) -> list[tuple[GenerationResult, SparseTensor, SparseTensor]]:
        """``num_samples`` generations (seeds ``seed``, ``seed + 1``, ...) sharing one preprocessing and one
        conditioning; each ``(result, shape latent, texture latent)``, the latents denormalised."""
        ptype = pipeline_type or self.default_pipeline_type
        if ptype not in PIPELINE_TYPES:
            raise ValueError(f"pipeline type {ptype!r} is not one of {list(PIPELINE_TYPES)}")
        sampler_params = dict(sampler_params or {})
        unknown = sorted(set(sampler_params) - set(STAGES))
        if unknown:
            raise ValueError(f"sampler_params: unknown stage(s) {unknown}; known: {list(STAGES)}")
        specs = {s: self.sampler_for(s, sampler_params.get(s)) for s in STAGES}
        modes = multi_image_modes(multi_image, STAGES)
        cap = self.max_num_tokens if max_num_tokens is None else int(max_num_tokens)
        shared = StageClock(self.device, progress)
        with shared.stage("preprocess"):
            views = self._prepare_images(image, preprocess)
        with shared.stage("condition", total=2):
            size = self.conditioner.image_size
            cond_512 = self._condition(views, size)
            cond_1024 = self._condition(views, 2 * size) if ptype != "512" else None
        out = []
        for i in range(num_samples):
            clock = StageClock(self.device, progress)
            clock.timings.update(shared.timings)
            out.append(self._sample_one(views, cond_512, cond_1024, ptype, seed + i, specs, modes, cap, clock))
        return out

    def _sample_one(self, views: list[Image.Image], cond_512: list[torch.Tensor],
                    cond_1024: Optional[list[torch.Tensor]], ptype: str, seed: int, specs: dict[str, SamplerSpec],
                    modes: dict[str, str], cap: int, clock: StageClock,
                    ) -> tuple[GenerationResult, SparseTensor, SparseTensor]:
        """Every stage after the conditioning, from noise drawn by one CPU generator seeded with ``seed``."""
        tokens: dict[str, int] = {"cond_512": int(cond_512[0].shape[1])}
        if cond_1024 is not None:
            tokens["cond_1024"] = int(cond_1024[0].shape[1])
        fallbacks: dict[str, Any] = {}
        gen = torch.Generator("cpu").manual_seed(int(seed))
        cascade = ptype.endswith("_cascade")

        # sparse structure
        flow = self.models["sparse_structure_flow_model"]
        spec = specs["sparse_structure"]
        with clock.stage("sparse_structure", total=int(spec.params["steps"]) + 1) as bar:
            R = flow.resolution
            noise = self._noise(gen, 1, flow.in_channels, R, R, R)
            with self._on_device(flow):
                z = self._sample(spec, flow, noise, cond_512, bar, modes["sparse_structure"])
            with self._on_device(self.models["sparse_structure_decoder"]) as dec, self._autocast():
                logits = dec(z).float()[0, 0]
            bar.update(1)
            occ = logits > 0
            tokens["ss_occupied"] = int(occ.sum())
            if not bool(occ.any()):
                k = min(self.ss_fallback_topk, occ.numel())
                flat = torch.zeros(occ.numel(), dtype=torch.bool, device=occ.device)
                flat[logits.flatten().topk(k).indices] = True
                occ = flat.view_as(occ)
                fallbacks["ss_topk"] = k
            if ptype != "1024":
                occ = F.max_pool3d(occ[None, None].float(), 2)[0, 0] > 0.5
            grid = int(occ.shape[-1])
            coords = torch.nonzero(occ).to(torch.int32)
        tokens["ss_tokens"] = int(coords.shape[0])

        # shape at the SS grid
        key = "shape_slat_flow_model_1024" if ptype == "1024" else "shape_slat_flow_model_512"
        cond = cond_1024 if ptype == "1024" else cond_512
        slat = self._shape_flow(key, coords, cond, specs["shape_slat"], modes["shape_slat"], gen, clock, "shape")

        decoder = self.models["shape_slat_decoder"]
        levels = decoder.num_levels
        resolution = grid * 2 ** levels
        if cascade:
            with clock.stage("cascade"), self._on_device(decoder), self._autocast():
                up = decoder(slat)
                fine = up.structures[-1].coords[:, 1:]
                fine_res = grid * 2 ** len(up.subdivisions)
                if fine.shape[0] == 0:
                    fine, fine_res = coords.to(self.device), grid
                    fallbacks["cascade_empty_subdivision"] = True
                target = 1024 if ptype == "1024_cascade" else 1536
                lowered = []
                while True:
                    g = target // 16
                    q = requantize_coords(fine, fine_res, g)
                    if q.shape[0] < cap or target <= 1024:
                        break
                    lowered.append((target, int(q.shape[0])))
                    target -= CASCADE_STEP
            tokens["cascade_tokens"] = int(q.shape[0])
            fallbacks["cascade_lowered"] = [{"resolution": r, "tokens": n} for r, n in lowered]
            slat = self._shape_flow("shape_slat_flow_model_1024", q, cond_1024, specs["shape_slat"],
                                    modes["shape_slat"], gen, clock, "shape_cascade")
            resolution = g * 2 ** levels

        with clock.stage("shape_decode"), self._on_device(decoder), self._autocast():
            out = decoder(slat, max_voxels=self.max_decoded_voxels)
            heads = decoder.heads(out.out)
            ov = decoded_ovoxels(out.out, heads, resolution)[0]
            guide = out.guide
        tokens["decoded_voxels"] = ov.num_voxels

        # material
        key = "tex_slat_flow_model_512" if ptype == "512" else "tex_slat_flow_model_1024"
        ov.attrs, tex = self._material(self.models[key], self.models["tex_slat_decoder"], slat,
                                       cond_512 if ptype == "512" else cond_1024, specs["tex_slat"],
                                       modes["tex_slat"], gen, clock, guide, out.out.coords)

        with clock.stage("mesh"):
            ov = ov.cpu()
            verts, faces = ovoxel_to_mesh(ov, oriented=True)
            if faces.shape[0] == 0:
                raise GenerationError(f"the decoded shape ({ov.num_voxels} voxels at {resolution}³) has no faces")
            verts, faces, holes = fill_holes(verts.detach(), faces, self.max_hole_perimeter)
        info = {
            "pipeline_type": ptype, "seed": int(seed), "resolution": int(resolution),
            "samplers": {s: {"name": sp.name, "sigma_min": sp.sigma_min, "params": dict(sp.params)}
                         for s, sp in specs.items()},
            "views": len(views), "multi_image": modes, "max_num_tokens": cap, "tokens": tokens, "fallbacks": fallbacks,
            "mesh": {"vertices": int(verts.shape[0]), "faces": int(faces.shape[0]), "holes_filled": holes},
            "timings_s": clock.timings, "device": str(self.device), "precision": self.precision,
        }
        if self.lora_scales:
            info["lora_scale"] = self.lora_scales
        return GenerationResult(ov, verts, faces, views[0], info, views), slat, tex

    def _shape_flow(self, key: str, coords: torch.Tensor, cond: list[torch.Tensor], spec: SamplerSpec,
                    multi_mode: str, gen: torch.Generator, clock: StageClock, stage: str) -> SparseTensor:
        flow = self.models[key]
        with clock.stage(stage, total=int(spec.params["steps"])) as bar:
            c = torch.cat([torch.zeros_like(coords[:, :1]), coords], 1).to(self.device)
            noise = SparseTensor(self._noise(gen, coords.shape[0], flow.in_channels), c)
            with self._on_device(flow):
                slat = self._sample(spec, flow, noise, cond, bar, multi_mode)
            return self.normalization["shape"].denormalize(slat)

    # -- export --------------------------------------------------------------------------------------
    def export_glb(self, result: GenerationResult, path: Union[str, Path], *, decimation_target: int = 1_000_000,
                   texture_size: int = 4096, progress: bool = True) -> dict:
        """Write ``result`` as a GLB with baked PBR textures; returns the export summary (also stored in
        ``result.info["glb"]``, with the time in ``result.info["timings_s"]["glb"]`` and the written mesh's
        :func:`~trellis2.ovoxel.quality.mesh_quality` in ``result.info["mesh_quality"]``)."""
        t0 = time.perf_counter()
        summary = ovoxel_to_glb(result.ovoxel, path, texture_size=int(texture_size), simplify_to=int(decimation_target),
                                mesh=(result.vertices, result.faces), progress=progress)
        result.info["glb"] = {k: v for k, v in summary.items() if k != "mesh_quality"}
        result.info["mesh_quality"] = summary["mesh_quality"]
        result.info["timings_s"]["glb"] = round(time.perf_counter() - t0, 4)
        return summary


class Trellis2ImageTo3DPipeline(ImageTo3DPipeline):
    """:class:`ImageTo3DPipeline` under the official class name, whose :meth:`run` has the official signature
    and return convention: a list of ``num_samples`` results (``(results, (shape_slat, tex_slat, resolution))``
    with ``return_latent``), seed 42 by default, so the official scripts' ``pipeline.run(image)[0]`` works."""

    @torch.no_grad()
    def run(self, image: Union[ImageInput, Sequence[ImageInput]], num_samples: int = 1, seed: int = OFFICIAL_RUN_SEED,
            sparse_structure_sampler_params: Optional[Mapping[str, Any]] = None,
            shape_slat_sampler_params: Optional[Mapping[str, Any]] = None,
            tex_slat_sampler_params: Optional[Mapping[str, Any]] = None, preprocess_image: bool = True,
            return_latent: bool = False, pipeline_type: Optional[str] = None, max_num_tokens: Optional[int] = None,
            *, progress: bool = True, multi_image: Union[None, str, Mapping[str, Optional[str]]] = None) -> Any:
        """The official ``run``; see :meth:`ImageTo3DPipeline.run` (the official call)."""
        return super().run(image, num_samples=num_samples, seed=seed,
                           sparse_structure_sampler_params=sparse_structure_sampler_params or {},
                           shape_slat_sampler_params=shape_slat_sampler_params or {},
                           tex_slat_sampler_params=tex_slat_sampler_params or {}, preprocess_image=preprocess_image,
                           return_latent=return_latent, pipeline_type=pipeline_type, max_num_tokens=max_num_tokens,
                           progress=progress, multi_image=multi_image)
