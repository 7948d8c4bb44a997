"""Image-conditioned structured-latent flows: ``shape_flow`` and ``material_flow`` (paper Sec. 3.3;
official ``slat_flow_img2shape_dit_1_3B_{512,1024}_bf16`` / ``slat_flow_imgshape2tex_dit_1_3B_{512,1024}_bf16``).

Data (the ``latent`` data module): ``batch["latent"]``, a :class:`~trellis2.sparse.SparseTensor` of SC-VAE
latents (32 channels on ``unique(coords // 16)``; the shape latent for the shape flow, the material latent
for the material flow), stored un-normalised; the material flow also reads ``batch["shape_latent"]`` (the
shape latent on the same voxels). The condition is one prompt view per asset: ``batch["image"]`` (B, 3, S, S)
encoded on the fly by the frozen image conditioner, or pre-computed tokens ``batch["cond"]`` (B, N, C).

Normalisation: per channel, ``(z − mean) / std`` with ``latent_stats``: a ``{mean, std}`` mapping, the path
of the statistics file the encoding tool writes beside the latents (``latent_<name>_stats.json``, computed
over the training split), ``official`` (the released checkpoints' hard-coded numbers,
:data:`OFFICIAL_LATENT_STATS`; use them to fine-tune or sample official weights) or ``None`` (identity).
The material flow normalises its ``concat_cond`` with ``shape_stats`` (official: the shape statistics).

Training (official): t ~ U(0, 1), x_t = (1 − t)·x0 + (σ + (1 − σ)·t)·ε, the DiT predicts ``v = (1 − σ)·ε − x0``
from (x_t, 1000·t, cond[, concat_cond]), MSE over all token × channel entries; CFG dropout 0.1 to zeros.
AdamW lr 1e-4 betas (0.9, 0.95) wd 0.01, EMA 0.9999 and the adaptive clipping come from the config and the
callbacks. With ``elastic`` set, a :class:`~trellis2.models.dit.LinearMemoryController` chooses per batch how
many blocks are checkpointed (logged as ``train/checkpoint_blocks`` and ``train/memory_ratio``; on CUDA the
step's peak memory is fed back to the controller).

Validation: the loss at fixed draws; then, for the first ``val_samples`` samples of the first validation batch,
latents are generated on the batch's own voxels with the configured sampler and decoded by the frozen SC-VAE
decoder, next to the decode of the true latent (the SC-VAE reconstruction, the reference):

* shape: meshes (predicted subdivisions and flags); ``val/md`` (mesh distance ×1e6, see
  :func:`trellis2.metrics.geometry.mesh_distance`) and ``val/f1`` of the generated mesh to the reference; the
  image rows are normal maps, reference | generated;
* material: the shape decoder (``shape_decoder``) decodes the true shape latent into the fine voxels and the
  subdivision guide, the material decoder decodes both material latents along it; ``val/psnr_base_color``
  and ``val/psnr`` (all 6 attributes, in [0, 1]) of the generated to the reference; the image rows are the
  base colour rendered on the decoded mesh, reference | generated.

The image is kept in ``validation_images`` for the ``validation_images`` callback, which sends it to every
logger that takes images.

Frozen parts (conditioner, SC-VAE decoders) are outside the module tree: not trained, not in checkpoints,
rebuilt from their weights (``*_weights``: an exported ``<name>.safetensors`` with its ``.json``, an SC-VAE
training checkpoint (its ``decoder`` export, EMA weights) or a plain state-dict file).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import numpy as np
import torch

from trellis2 import sparse as sp
from trellis2.flow.normalization import LatentNormalization
from trellis2.metrics.geometry import mesh_distance
from trellis2.metrics.image import PSNR_CAP_DB
from trellis2.models.conditioners import build_conditioner
from trellis2.models.dit import LinearMemoryController
from trellis2.models.scvae import SubdivisionGuide, VoxelBudgetExceeded
from trellis2.models.scvae.mesh import decoded_ovoxels, ovoxel_meshes
from trellis2.registry import SYSTEMS
from trellis2.render import VoxelAttributes, eval_cameras, render_mesh
from trellis2.systems.flow import (FlowInputs, FlowMatchingSystem, FrozenModules, conditioner_tokens,
                                   load_frozen_module)

__all__ = ["OFFICIAL_LATENT_STATS", "resolve_latent_stats", "SLatFlowSystem",
           "ShapeFlowSystem", "MaterialFlowSystem", "attribute_psnr"]

log = logging.getLogger(__name__)

# The released pipeline's `shape_slat_normalization` / `tex_slat_normalization` (32 channels each; the same
# numbers at 512 and 1024).
OFFICIAL_LATENT_STATS: dict[str, dict[str, tuple[float, ...]]] = {
    "shape": {
        "mean": (0.781296, 0.018091, -0.495192, -0.558457, 1.060530, 0.093252, 1.518149, -0.933218, -0.732996,
                 2.604095, -0.118341, -2.143904, 0.495076, -2.179512, -2.130751, -0.996944, 0.261421, -2.217463,
                 1.260067, -0.150213, 3.790713, 1.481266, -1.046058, -1.523667, -0.059621, 2.220780, 1.621212,
                 0.877230, 0.567247, -3.175944, -3.186688, 1.578665),
        "std": (5.972266, 4.706852, 5.445010, 5.209927, 5.320220, 4.547237, 5.020802, 5.444004, 5.226681, 5.683095,
                4.831436, 5.286469, 5.652043, 5.367606, 5.525084, 4.730578, 4.805265, 5.124013, 5.530808, 5.619001,
                5.103930, 5.417670, 5.269677, 5.547194, 5.634698, 5.235274, 6.110351, 5.511298, 6.237273, 4.879207,
                5.347008, 5.405691),
    },
    "material": {
        "mean": (3.501659, 2.212398, 2.226094, 0.251093, -0.026248, -0.687364, 0.439898, -0.928075, 0.029398,
                 -0.339596, -0.869527, 1.038479, -0.972385, 0.126042, -1.129303, 0.455149, -1.209521, 2.069067,
                 0.544735, 2.569128, -0.323407, 2.293000, -1.925608, -1.217717, 1.213905, 0.971588, -0.023631,
                 0.106750, 2.021786, 0.250524, -0.662387, -0.768862),
        "std": (2.665652, 2.743913, 2.765121, 2.595319, 3.037293, 2.291316, 2.144656, 2.911822, 2.969419, 2.501689,
                2.154811, 3.163343, 2.621215, 2.381943, 3.186697, 3.021588, 2.295916, 3.234985, 3.233086, 2.260140,
                2.874801, 2.810596, 3.292720, 2.674999, 2.680878, 2.372054, 2.451546, 2.353556, 2.995195, 2.379849,
                2.786195, 2.775190),
    },
}

StatsSpec = Union[None, str, Mapping[str, Any]]


def resolve_latent_stats(spec: StatsSpec, kind: str) -> Optional[dict[str, list[float]]]:
    """``{mean, std}`` of a ``latent_stats`` spec: None, ``official`` (of ``kind``), a stats-file path or a mapping."""
    if spec is None:
        return None
    if isinstance(spec, str):
        if spec == "official":
            return {k: list(v) for k, v in OFFICIAL_LATENT_STATS[kind].items()}
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"latent stats file not found: {path} (written beside the latents by "
                                    "tools/encode_latents.py as latent_<name>_stats.json), or use 'official'")
        data = json.loads(path.read_text())
        if "mean" not in data or "std" not in data:
            raise KeyError(f"{path}: a latent stats file needs 'mean' and 'std' (the statistics split was empty?)")
        return {"mean": list(data["mean"]), "std": list(data["std"])}
    spec = dict(spec)
    if set(spec) != {"mean", "std"}:
        raise ValueError(f"latent stats take exactly mean and std, got {sorted(spec)}")
    return {"mean": list(spec["mean"]), "std": list(spec["std"])}


def _decoder_spec(spec: Optional[Mapping[str, Any]]) -> Optional[dict[str, Any]]:
    """The decoder part of an SC-VAE model config ``{encoder, decoder}``, or a decoder config as it is."""
    if spec is None:
        return None
    spec = dict(spec)
    return dict(spec["decoder"]) if "decoder" in spec and "name" not in spec else spec


def _tile(maps: torch.Tensor) -> np.ndarray:
    """(V, 3, H, W) in [0, 1] → (H, V·W, 3) float."""
    img = maps.detach().float().clamp(0, 1).cpu().permute(0, 2, 3, 1)
    return torch.cat(list(img), dim=1).numpy()


class SLatFlowSystem(FlowMatchingSystem):
    """Shared part of the shape and material flows (see the module docstring).

    Args:
        model: the DiT config (``{name: shape_flow | material_flow, ...}``).
        conditioner: ``{name: dinov3 | dinov2, model, image_size, ...}``, or ``None`` with pre-computed ``cond``.
        scvae: the SC-VAE model config ``{encoder, decoder}`` (as ``conf/model/scvae_*.yaml``; only the decoder
            is built, frozen) or the decoder's MODELS config alone; ``scvae_weights`` the decoder's weights (an
            SC-VAE training checkpoint or an exported decoder). Without it validation computes the loss only.
        latent_stats: the flow target's normalisation (see :func:`resolve_latent_stats`).
        val_samples: samples of the first validation batch generated and decoded (0: none).
        log_images: of those, how many rows go into the validation image (0: none).
        image_size: side of each rendered view of the validation image.
        val_points: surface samples per mesh of the validation MD / F1.
        val_max_voxels: voxel budget of a validation decode (a decode that would exceed it is skipped).
        elastic: ``{budget_bytes (None: the CUDA device's memory), target_ratio, max_ratio_start,
            buffer_size, refit_every}`` for elastic gradient checkpointing, or ``None`` (fixed
            ``grad_checkpointing``).
        Other arguments: see :class:`~trellis2.systems.flow.FlowMatchingSystem`.
    """

    kind = "shape"

    def __init__(self, model: Mapping[str, Any], conditioner: Optional[Mapping[str, Any]] = None,
                 scvae: Optional[Mapping[str, Any]] = None, scvae_weights: Optional[str] = None,
                 latent_stats: StatsSpec = None, val_samples: int = 0, log_images: int = 0, image_size: int = 128,
                 val_points: int = 20000, val_max_voxels: Optional[int] = 2_000_000,
                 elastic: Optional[Mapping[str, Any]] = None, timestep_sampler: Any = "uniform", **flow: Any):
        super().__init__(model, timestep_sampler=timestep_sampler, **flow)
        self.frozen = FrozenModules(
            conditioner=None if conditioner is None else build_conditioner(dict(conditioner)),
            decoder=load_frozen_module(_decoder_spec(scvae), scvae_weights, f"{self.kind} SC-VAE decoder"),
        )
        self.normalization = LatentNormalization(self.model.out_channels)
        self._pending_stats: dict[str, tuple[StatsSpec, str]] = {}
        self.set_stats("normalization", latent_stats, self.kind)
        self.val_samples, self.log_images = int(val_samples), int(log_images)
        self.image_size, self.val_points = int(image_size), int(val_points)
        self.val_max_voxels = val_max_voxels
        self.elastic = dict(elastic) if elastic else None
        if self.elastic is not None:
            known = {"budget_bytes", "target_ratio", "max_ratio_start", "buffer_size", "refit_every"}
            unknown = sorted(set(self.elastic) - known)
            if unknown:
                raise ValueError(f"{self.kind}_flow.elastic: unknown keys {unknown}; known: {sorted(known)}")
        self.validation_images: dict[str, np.ndarray] = {}

    def set_stats(self, attr: str, spec: StatsSpec, kind: str) -> None:
        """Normalisation ``attr`` from ``spec``; a statistics file that does not exist yet (written by the data
        module's ``prepare_data``) is read in :meth:`setup`."""
        if isinstance(spec, str) and spec != "official" and not Path(spec).is_file():
            self._pending_stats[attr] = (spec, kind)
            return
        current = getattr(self, attr)
        stats = resolve_latent_stats(spec, kind) or {}
        setattr(self, attr, LatentNormalization(current.mean.numel(), stats.get("mean"), stats.get("std"),
                                                what=f"{kind} latent stats").to(current.mean.device))

    def setup(self, stage: str) -> None:
        super().setup(stage)
        pending, self._pending_stats = self._pending_stats, {}
        for attr, (spec, kind) in pending.items():
            self.set_stats(attr, spec, kind)
            if attr in self._pending_stats:
                raise FileNotFoundError(f"{self.kind}_flow: latent stats file not found: {spec} (written beside the "
                                        "latents by tools/encode_latents.py), or use latent_stats=official")

    # --- elastic checkpointing ---------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        super().on_fit_start()
        if self.elastic is None:
            return
        opts = dict(self.elastic)
        budget = opts.pop("budget_bytes", None)
        if budget is None:
            if self.device.type != "cuda":
                raise ValueError(f"{self.kind}_flow.elastic needs budget_bytes off CUDA (device {self.device})")
            budget = torch.cuda.get_device_properties(self.device).total_memory
        self.model.memory_controller = LinearMemoryController(float(budget), seed=self.seed, **opts)
        log.info("%s flow: elastic checkpointing, budget %.2f GiB, target ratio %s", self.kind, budget / 2**30,
                 opts.get("target_ratio", 0.75))

    def on_train_batch_start(self, batch, batch_idx):
        if self.model.memory_controller is not None and self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)

    def on_train_batch_end(self, outputs, batch, batch_idx) -> None:
        controller = self.model.memory_controller
        if controller is None:
            return
        self.log("train/checkpoint_blocks", float(self.model.last_checkpoint_blocks), on_step=True, on_epoch=False)
        self.log("train/memory_ratio", float(self.model.last_memory_ratio), on_step=True, on_epoch=False)
        if self.device.type == "cuda":
            controller.observe(self.model.last_num_tokens, self.model.last_memory_ratio,
                               torch.cuda.max_memory_allocated(self.device))

    # --- inputs ----------------------------------------------------------------------------------------
    def _latent(self, batch: Mapping[str, Any], key: str) -> sp.SparseTensor:
        if key not in batch:
            raise KeyError(f"{self.kind}_flow: a batch needs `{key}` latents, got {sorted(batch)}")
        z = batch[key]
        if not isinstance(z, sp.SparseTensor):
            raise TypeError(f"{self.kind}_flow: `{key}` must be a SparseTensor, got {type(z).__name__}")
        if z.feats.dim() != 2 or z.feats.shape[1] != self.model.out_channels:
            raise ValueError(f"{self.kind}_flow: `{key}` latents have {tuple(z.feats.shape[1:])} channels, the model "
                             f"predicts {self.model.out_channels}")
        return z.replace(z.feats.float())

    def latents(self, batch: Mapping[str, Any]) -> sp.SparseTensor:
        """Normalised flow targets x0 (a SparseTensor (N, C))."""
        return self.normalization.normalize(self._latent(batch, "latent"))

    def condition(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Conditioner tokens (B, N, C): pre-computed ``cond`` or the conditioner on ``image``."""
        return conditioner_tokens(batch, self.frozen.get("conditioner"), f"{self.kind}_flow")

    def model_kwargs(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        return {}

    def flow_inputs(self, batch: Mapping[str, Any]) -> FlowInputs:
        return FlowInputs(self.latents(batch), self.condition(batch), self.model_kwargs(batch))

    # --- generation ------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_latents(self, structure: sp.SparseTensor, cond: torch.Tensor, generator: Optional[torch.Generator] = None,
                       model_kwargs: Optional[Mapping[str, Any]] = None, **overrides: Any) -> sp.SparseTensor:
        """De-normalised latents sampled on the voxels of ``structure`` for ``cond`` (``overrides`` replace
        sampler parameters, e.g. ``steps=50``); the null condition is zeros."""
        device = structure.feats.device
        noise = torch.randn((structure.feats.shape[0], self.model.out_channels), generator=generator,
                            device=generator.device if generator is not None else device).to(device)
        was_training = self.model.training
        self.model.eval()
        try:
            out = self.sample(structure.replace(noise), cond, model_kwargs=dict(model_kwargs or {}), **overrides)
        finally:
            self.model.train(was_training)
        return self.normalization.denormalize(out.samples)

    # --- validation ------------------------------------------------------------------------------------
    def generates_in_validation(self) -> bool:
        return self.val_samples > 0 and self.frozen.get("decoder") is not None

    def validate_generation(self, batch: Mapping[str, Any], inputs: FlowInputs) -> None:
        n = min(self.val_samples, inputs.x0.batch_size)
        keep = list(range(n))
        gen = torch.Generator(device=inputs.x0.feats.device).manual_seed(self.seed)
        kwargs = {k: v.select(keep) for k, v in inputs.model_kwargs.items()}
        truth = self.normalization.denormalize(inputs.x0.select(keep))
        generated = self.sample_latents(truth, inputs.cond[:n], generator=gen, model_kwargs=kwargs)
        metrics, image = self.evaluate_generation(batch, keep, truth, generated)
        for key, value in metrics.items():
            self.log(f"val/{key}", float(value), on_epoch=True, batch_size=n, sync_dist=True)
        if image is not None and self.log_images:
            self.validation_images[f"val/{self.kind}_generated"] = image  # logged by the validation_images callback

    def evaluate_generation(self, batch, keep, truth, generated) -> tuple[dict[str, float], Optional[np.ndarray]]:
        raise NotImplementedError  # pragma: no cover - per kind

    def _render(self, vertices: torch.Tensor, faces: torch.Tensor, field: Optional[VoxelAttributes] = None) -> np.ndarray:
        cams = eval_cameras(resolution=self.image_size)
        if faces.numel() == 0:
            return np.zeros((self.image_size, self.image_size * len(cams), 3), np.float32)
        v, f = vertices.detach().float().cpu(), faces.detach().cpu()
        if field is None:
            maps = render_mesh(v, f, cams, self.image_size)
            return _tile((maps["normal"] * 0.5 + 0.5) * maps["mask"])
        maps = render_mesh(v, f, cams, self.image_size, {"attrs": field})
        return _tile(maps["attrs"][:, :3])


def attribute_psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """PSNR (dB, capped at ``PSNR_CAP_DB``) of voxel attributes in [0, 1] over all entries."""
    mse = float((pred.float() - target.float()).square().mean())
    return PSNR_CAP_DB if mse <= 10.0 ** (-PSNR_CAP_DB / 10.0) else -10.0 * float(np.log10(mse))


def _image(rows: list[np.ndarray]) -> Optional[np.ndarray]:
    if not rows:
        return None
    return (np.concatenate(rows, 0) * 255 + 0.5).clip(0, 255).astype(np.uint8)


@SYSTEMS.register("shape_flow")
class ShapeFlowSystem(SLatFlowSystem):
    """The image-conditioned shape flow (official ``slat_flow_img2shape_dit_1_3B_*``)."""

    kind = "shape"

    @torch.no_grad()
    def decode_meshes(self, latents: sp.SparseTensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``(vertices, faces)`` per sample: the shape decoder with its own predicted structure and flags."""
        decoder = self.frozen.get("decoder")
        if decoder is None:
            raise ValueError("shape_flow: decoding meshes needs a decoder")
        dec = decoder(latents.replace(latents.feats.float()), max_voxels=self.val_max_voxels)
        heads = decoder.heads(dec.out)
        return ovoxel_meshes(decoded_ovoxels(dec.out, heads, decoder.resolution), train=False)

    def evaluate_generation(self, batch, keep, truth, generated):
        try:
            ref_meshes, gen_meshes = self.decode_meshes(truth), self.decode_meshes(generated)
        except VoxelBudgetExceeded as exc:
            log.warning("shape_flow validation decode skipped: %s", exc)
            return {}, None
        md, f1, rows = [], [], []
        for i, ((rv, rf), (gv, gf)) in enumerate(zip(ref_meshes, gen_meshes)):
            if rf.numel() and gf.numel():
                d = mesh_distance(gv.cpu().numpy(), gf.cpu().numpy(), rv.cpu().numpy(), rf.cpu().numpy(),
                                  n_points=self.val_points, seed=self.seed + i)
                md.append(d.reported)
                f1.append(d.f1)
            if i < self.log_images:
                rows.append(np.concatenate([self._render(rv, rf), self._render(gv, gf)], 1))
        metrics = {"md": float(np.mean(md)), "f1": float(np.mean(f1))} if md else {}
        return metrics, _image(rows)


@SYSTEMS.register("material_flow")
class MaterialFlowSystem(SLatFlowSystem):
    """The image- and shape-conditioned material flow (official ``slat_flow_imgshape2tex_dit_1_3B_*``): the
    normalised shape latent (``batch["shape_latent"]``, ``shape_stats``) is the model's ``concat_cond``.

    Extra args: ``shape_stats`` (normalisation of the shape latent; official: the shape flow's statistics),
    ``shape_scvae`` / ``shape_scvae_weights`` (the frozen shape SC-VAE decoder, for the fine voxels, the
    subdivision guide and the mesh of the validation decode; as ``scvae``)."""

    kind = "material"

    def __init__(self, model: Mapping[str, Any], *, shape_stats: StatsSpec = None,
                 shape_scvae: Optional[Mapping[str, Any]] = None, shape_scvae_weights: Optional[str] = None,
                 **kwargs: Any):
        super().__init__(model, **kwargs)
        shape_channels = self.model.in_channels - self.model.out_channels
        if shape_channels < 1:
            raise ValueError(f"material_flow: the model takes {self.model.in_channels} input channels for "
                             f"{self.model.out_channels} outputs; it needs the shape latent's channels on top")
        self.shape_normalization = LatentNormalization(shape_channels)
        self.set_stats("shape_normalization", shape_stats, "shape")
        shape_dec = load_frozen_module(_decoder_spec(shape_scvae), shape_scvae_weights, "shape SC-VAE decoder")
        if shape_dec is not None:
            shape_dec.requires_grad_(False)
            shape_dec.eval()
            self.frozen.modules["shape_decoder"] = shape_dec

    def model_kwargs(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        if "shape_latent" not in batch:
            raise KeyError(f"material_flow: a batch needs `shape_latent` (data.concat_latent), got {sorted(batch)}")
        shape = batch["shape_latent"]
        latent = batch["latent"]
        if not torch.equal(shape.coords, latent.coords):
            raise ValueError("material_flow: the shape and material latents must lie on the same voxels")
        shape = shape.replace(shape.feats.float(), structure=latent.structure)
        return {"concat_cond": self.shape_normalization.normalize(shape)}

    @torch.no_grad()
    def decode_shape(self, shape_latent: sp.SparseTensor):
        """The shape decoder's output on the (de-normalised) shape latent: fine voxels, guide and heads."""
        decoder = self.frozen.get("shape_decoder")
        if decoder is None:
            raise ValueError("material_flow: decoding materials needs shape_scvae")
        return decoder(shape_latent.replace(shape_latent.feats.float()), max_voxels=self.val_max_voxels)

    @torch.no_grad()
    def decode_materials(self, latents: sp.SparseTensor, guide: SubdivisionGuide) -> sp.SparseTensor:
        """Material voxels: attributes (N, 6) in [0, 1] (base colour 0:3, metallic, roughness, alpha)."""
        out = self.frozen.get("decoder")(latents.replace(latents.feats.float()), guide).out
        return out.replace((out.feats.float() * 0.5 + 0.5).clamp(0, 1))

    def evaluate_generation(self, batch, keep, truth, generated):
        if self.frozen.get("shape_decoder") is None:
            return {}, None
        shape = self.model_kwargs(batch)["concat_cond"].select(keep)
        try:
            shape_dec = self.decode_shape(self.shape_normalization.denormalize(shape))
        except VoxelBudgetExceeded as exc:
            log.warning("material_flow validation decode skipped: %s", exc)
            return {}, None
        guide = shape_dec.guide
        ref, gen = self.decode_materials(truth, guide), self.decode_materials(generated, guide)
        metrics = {"psnr_base_color": attribute_psnr(gen.feats[:, :3], ref.feats[:, :3]),
                   "psnr": attribute_psnr(gen.feats, ref.feats)}
        rows = []
        if self.log_images:
            decoder = self.frozen.get("shape_decoder")
            heads = decoder.heads(shape_dec.out)
            meshes = ovoxel_meshes(decoded_ovoxels(shape_dec.out, heads, decoder.resolution), train=False)
            for i, (v, f) in enumerate(meshes[: self.log_images]):
                sl = ref.layout[i]
                coords = ref.coords[sl, 1:].cpu()
                row = [self._render(v, f, VoxelAttributes(coords, x.feats[sl].cpu(), decoder.resolution))
                       for x in (ref, gen)]
                rows.append(np.concatenate(row, 1))
        return metrics, _image(rows)
