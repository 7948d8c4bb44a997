"""SC-VAE training systems: ``shape_vae`` and ``material_vae`` (LightningModules).

Both hold ``self.encoder`` and ``self.decoder`` (built from ``model: {encoder: {...}, decoder: {...}}``
with MODELS names ``scvae_encoder`` / ``scvae_shape_decoder`` / ``scvae_material_decoder``) and train
them with teacher forcing: the decoder follows the encoder's own (ground-truth) structure, passed
explicitly as a :class:`~trellis2.models.scvae.SubdivisionGuide`.

Losses (weights from config; defaults are the paper's / official values):

* shape, stage 1 (``loss``): ``1e-2·MSE(vertex) + 0.1·BCE(flags) + 0.1·Σ_levels BCE(subdivision)
  + 1e-6·KL``;
* shape, stage 2 (``render`` set): plus ``1·L1(mask) + 10·L1(depth) + 1·[L1 + 0.2·(1−SSIM) +
  0.2·LPIPS](normal)``, rendering the decoded mesh (train-mode extraction: predicted vertices and split
  weights, ground-truth flags) and the ground-truth mesh from one training camera per sample whose near
  plane slices through the object;
* material, stage 1: ``1·L1(features) + 1e-6·KL``;
* material, stage 2 (``render`` set): plus, for the base-colour map and the metallic-roughness-alpha
  map rendered on the ground-truth geometry, ``[l1·L1 + 0.2·(1−SSIM) + 0.2·LPIPS]`` (official: l1 = 0).

Batches come from the ``ovoxel`` data module: ``shape`` (N, 6) = dual vertex in [0, 1] (3) and flags
0/1 (3), ``material`` (N, 6) in [−1, 1], ``meshes`` (normalised ground-truth meshes, optional).
"""

from __future__ import annotations

import dataclasses
import logging
import warnings
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trellis2 import sparse as sp
from trellis2.models.scvae import (
    SubdivisionGuide,
    VoxelBudgetExceeded,
    encode_shape_features,
    map_official_state_dict,
)
from trellis2.models.losses import kl_divergence
from trellis2.models.scvae.losses import binary_accuracy, bce_fp32, subdivision_losses
from trellis2.ovoxel import OVoxel, ovoxel_to_mesh
from trellis2.ovoxel.asset import Asset, Material
from trellis2.registry import SYSTEMS
from trellis2.systems.base import TrainingSystem
from trellis2.models.scvae.mesh import decoded_ovoxels, ovoxel_meshes
from trellis2.render import (LPIPSWeightsMissing, VoxelAttributes, get_rasterizer, load_lpips, lpips_loss, render_mesh,
                             sample_training_cameras, ssim, textured_mesh_from_asset)
from trellis2.models.loading import load_model
from trellis2.models.weights import LoadReport, load_state_dict_tolerant, read_state_dict

__all__ = [
    "SCVAESystem",
    "ShapeVAE",
    "MaterialVAE",
    "config_defaults",
]

log = logging.getLogger(__name__)

# The defaults of the loss and render settings are the system configs (conf/system/*.yaml, shipped
# inside the package as trellis2/conf): a system built in Python without them reads the same numbers.
SYSTEM_CONFIG_DIR = Path(__file__).resolve().parents[1] / "conf" / "system"


def config_defaults(config: str, key: str) -> dict[str, Any]:
    """``key`` (``loss`` / ``render``) of ``conf/system/<config>.yaml`` as a fresh dict."""
    from omegaconf import OmegaConf

    path = SYSTEM_CONFIG_DIR / f"{config}.yaml"
    node = OmegaConf.load(path).get(key)
    if node is None:
        raise KeyError(f"{path} has no `{key}` section")
    return dict(OmegaConf.to_container(node, resolve=True))


def _merge(defaults: Mapping[str, Any], given: Optional[Mapping[str, Any]], what: str) -> dict[str, Any]:
    given = dict(given or {})
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        raise ValueError(f"{what}: unknown keys {unknown}; known: {sorted(defaults)}")
    return {**defaults, **given}


class SCVAESystem(TrainingSystem):
    """Common part of the shape and material SC-VAE systems.

    Args:
        model: ``{encoder: {name, ...}, decoder: {name, ...}}``.
        expect_init_from: warn at the start of training when no ``init_from`` weights were loaded
            (stage 2 fine-tunes a stage-1 checkpoint; without one it trains from scratch).
        val_max_voxels: voxel budget of the unguided (inference) decode in validation.
        sample_posterior: decode a posterior sample in training (the VAE); False decodes the posterior
            mean, the latent the flows are trained on (a deterministic fit, for short CPU fits whose
            posterior is still wide: the decoder then learns on the latents it is later given).
        Other arguments: see :class:`~trellis2.systems.base.TrainingSystem`.
    """

    decoder_names: tuple[str, ...] = ()

    def __init__(
        self,
        model: Mapping[str, Any],
        optimizer: Optional[Mapping[str, Any]] = None,
        scheduler: Optional[Mapping[str, Any]] = None,
        grad_checkpointing: Optional[bool] = None,
        seed: int = 0,
        expect_init_from: bool = False,
        val_max_voxels: int = 4_000_000,
        sample_posterior: bool = True,
    ):
        super().__init__(model, optimizer, scheduler, grad_checkpointing, seed)
        for part in ("encoder", "decoder"):
            if not isinstance(self.model_config.get(part), Mapping):
                raise ValueError(f"{type(self).__name__}: model needs an `{part}` sub-config with a MODELS name")
        if self.decoder_names and self.model_config["decoder"].get("name") not in self.decoder_names:
            raise ValueError(
                f"{type(self).__name__}: model.decoder.name must be one of {list(self.decoder_names)}, "
                f"got {self.model_config['decoder'].get('name')!r}"
            )
        self.encoder = load_model(self.model_config["encoder"], what="encoder")
        self.decoder = load_model(self.model_config["decoder"], what="decoder")
        if self.encoder.latent_channels != self.decoder.latent_channels:
            raise ValueError(
                f"encoder latent_channels ({self.encoder.latent_channels}) != decoder latent_channels "
                f"({self.decoder.latent_channels})"
            )
        self.expect_init_from = bool(expect_init_from)
        self.val_max_voxels = int(val_max_voxels)
        self.sample_posterior = bool(sample_posterior)
        self.init_source: Optional[Any] = None
        self._lpips_holder: list[nn.Module] = []  # kept out of the state dict (frozen, not trained)
        self._rasterizer_holder: list[Any] = []  # one rasterizer (and its per-device contexts) per system

    def rasterizer(self, name: str):
        """The rasterizer ``name`` (``render.rasterizer``), made once and reused by every render loss."""
        if not self._rasterizer_holder:
            self._rasterizer_holder.append(get_rasterizer(name, self.device))
        return self._rasterizer_holder[0]

    # --- spine hooks ------------------------------------------------------------------------------
    def exportable_modules(self):
        return {
            "encoder": (self.encoder, self.model_config["encoder"]),
            "decoder": (self.decoder, self.model_config["decoder"]),
        }

    def load_initial_weights(self, source, *, use_ema: bool = True):
        """As the base class, plus official per-network files: a single ``.safetensors``/``.pt`` weights
        file or a list of them is placed under ``encoder.``/``decoder.`` by its key set."""
        if isinstance(source, (list, tuple)):
            report = LoadReport()
            for item in source:
                report.merge(self.load_initial_weights(item, use_ema=use_ema))
            self.init_source = list(source)
            return report
        if not isinstance(source, Mapping) and _is_plain_weights_file(Path(source)):
            state = map_official_state_dict(read_state_dict(source), {"encoder": self.encoder, "decoder": self.decoder})
            report = load_state_dict_tolerant(self, state)
        else:
            report = super().load_initial_weights(source, use_ema=use_ema)
        self.init_source = source
        return report

    def convert_init_state_dict(self, module_name, state):
        if module_name is None:  # a whole-system state dict, or an official per-network file
            try:
                return map_official_state_dict(state, {"encoder": self.encoder, "decoder": self.decoder})
            except ValueError:  # foreign keys: the tolerant loader reports them as unexpected
                return state
        return state

    def on_fit_start(self) -> None:
        self.warn_if_uninitialised(resuming=getattr(self._trainer, "ckpt_path", None) is not None)

    def warn_if_uninitialised(self, resuming: bool = False) -> bool:
        """Warn (and return True) when this stage expects ``init_from`` weights but got none."""
        if self.expect_init_from and self.init_source is None and not resuming:
            msg = (
                f"{type(self).__name__}: this stage fine-tunes a previous stage but no init_from weights were "
                "given; training from scratch (set init_from=<stage-1 checkpoint or official weights>)"
            )
            warnings.warn(msg, UserWarning, stacklevel=1)
            log.warning(msg)
            return True
        return False

    # --- helpers ----------------------------------------------------------------------------------
    def _lpips(self, pretrained: Union[bool, str], path: Optional[str]) -> nn.Module:
        """The LPIPS network of the render losses; ``pretrained="auto"``: the VGG16 trunk when its weights
        are on disk, else a random trunk, with a warning (a CPU demo where the weights cannot be fetched)."""
        if not self._lpips_holder:
            if pretrained == "auto":
                try:
                    model = load_lpips(pretrained=True, backbone_path=path)
                except LPIPSWeightsMissing as exc:
                    warnings.warn(f"LPIPS loss with a random VGG16 trunk: {exc}", RuntimeWarning, stacklevel=2)
                    model = load_lpips(pretrained=False)
            else:
                model = load_lpips(pretrained=bool(pretrained), backbone_path=path)
            self._lpips_holder.append(model)
        model = self._lpips_holder[0]
        if next(model.parameters()).device != self.device:
            model.to(self.device)
        return model

    def _batch_size(self, batch: Mapping[str, Any]) -> int:
        keys = batch.get("keys")
        return len(keys) if keys is not None else 1

    def _log_terms(self, prefix: str, terms: Mapping[str, torch.Tensor], batch_size: int, on_step: bool) -> None:
        values = {f"{prefix}/{k}": v.detach().float() for k, v in terms.items() if k != "loss"}
        self.log_dict(values, on_step=on_step, on_epoch=not on_step, batch_size=batch_size, sync_dist=not on_step)
        self.log(f"{prefix}/loss", terms["loss"].detach().float(), on_step=on_step, on_epoch=not on_step,
                 prog_bar=True, batch_size=batch_size, sync_dist=not on_step)

    def _encode(self, x: sp.SparseTensor, train: bool):
        sample = train and self.sample_posterior
        gen = self.step_generator(x.device) if sample else None
        return self.encoder(x, sample_posterior=sample, generator=gen)

    def training_step(self, batch, batch_idx):
        terms = self.compute_losses(batch, train=True)
        self._log_terms("train", terms, self._batch_size(batch), on_step=True)
        return terms["loss"]

    def validation_step(self, batch, batch_idx):
        if batch.get("is_padding"):
            return
        with torch.no_grad():
            terms, outputs = self._losses(batch, train=False)
            terms.update(self._metrics(batch, outputs))
        self._log_terms("val", terms, self._batch_size(batch), on_step=False)

    def compute_losses(self, batch: Mapping[str, Any], train: bool) -> dict[str, torch.Tensor]:
        """Loss terms and the weighted total ``loss`` of one batch (``train``: sample the posterior)."""
        return self._losses(batch, train)[0]

    def validation_metrics(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Metrics of the posterior-mean, teacher-forced decode (and, for shapes, the unguided one)."""
        return self._metrics(batch, self.forward_teacher(batch, train=False))

    def forward_teacher(self, batch: Mapping[str, Any], train: bool):  # pragma: no cover
        raise NotImplementedError

    def _losses(self, batch, train: bool):  # pragma: no cover - (terms, forward_teacher outputs)
        raise NotImplementedError

    def _metrics(self, batch, outputs) -> dict[str, torch.Tensor]:
        return {}

    def reconstruct(self, batch: Mapping[str, Any], max_samples: int = 4) -> list[dict[str, Any]]:  # pragma: no cover
        """Inference reconstructions of the first samples of ``batch`` (for the reconstruction callback)."""
        raise NotImplementedError


def _is_plain_weights_file(path: Path) -> bool:
    if not path.is_file():
        raise FileNotFoundError(f"init_from: file not found: {path}")
    if path.suffix == ".safetensors":
        return True
    obj = torch.load(path, map_location="cpu", weights_only=True)
    return not (isinstance(obj, dict) and "pytorch-lightning_version" in obj)


def _render_views(verts, faces, cameras, resolution, normal_facing, rasterizer, attrs=None, antialias=True):
    if faces.numel() == 0:  # nothing decoded yet: empty maps, no gradient
        b = len(cameras)
        z = lambda c: verts.new_zeros(b, c, resolution, resolution)  # noqa: E731
        out = {"mask": z(1), "depth": z(1), "normal": z(3)}
        for name in attrs or {}:
            out[name] = z(attrs[name].feats.shape[1] if hasattr(attrs[name], "feats") else attrs[name].shape[-1])
        return out
    return render_mesh(
        verts, faces, cameras, resolution, attrs, normal_space="camera", normal_facing=normal_facing,
        antialias=antialias, backend=rasterizer,
    )


def _image_group(pred: torch.Tensor, gt: torch.Tensor, l1: float, ssim_w: float, lpips_w: float, lpips_model):
    """``l1·L1 + ssim_w·(1−SSIM) + lpips_w·LPIPS`` and its parts (images in [0, 1])."""
    parts = {"l1": F.l1_loss(pred, gt), "ssim": 1.0 - ssim(pred, gt)}
    total = l1 * parts["l1"] + ssim_w * parts["ssim"]
    if lpips_w:
        parts["lpips"] = lpips_loss(lpips_model, pred.clamp(0, 1), gt.clamp(0, 1))
        total = total + lpips_w * parts["lpips"]
    return total, parts


# ==================================================================================================
@SYSTEMS.register("shape_vae")
class ShapeVAE(SCVAESystem):
    """Shape SC-VAE (flexible dual grid). See the module docstring for the losses.

    Args:
        loss: weights ``{vertex, flag, subdivision, kl}``.
        render: ``None`` (stage 1) or the stage-2 render-loss settings (keys of ``render`` in conf/system/shape_vae_stage2.yaml).
        sample_posterior: see :class:`SCVAESystem` (conf/system/shape_vae.yaml).
    """

    decoder_names = ("scvae_shape_decoder",)

    def __init__(
        self,
        model: Mapping[str, Any],
        optimizer: Optional[Mapping[str, Any]] = None,
        scheduler: Optional[Mapping[str, Any]] = None,
        grad_checkpointing: Optional[bool] = None,
        seed: int = 0,
        expect_init_from: bool = False,
        val_max_voxels: int = 4_000_000,
        loss: Optional[Mapping[str, float]] = None,
        render: Optional[Mapping[str, Any]] = None,
        sample_posterior: bool = True,
    ):
        super().__init__(model, optimizer, scheduler, grad_checkpointing, seed, expect_init_from, val_max_voxels,
                         sample_posterior)
        self.loss_weights = _merge(config_defaults("shape_vae", "loss"), loss, "shape_vae.loss")
        self.render_cfg = None if render is None else _merge(config_defaults("shape_vae_stage2", "render"), render, "shape_vae.render")

    @property
    def resolution(self) -> int:
        return self.decoder.resolution

    def _inputs(self, batch):
        x = batch["shape"]
        if x.feats.shape[1] != 6:
            raise ValueError(f"shape batch must be (N, 6) = dual vertex (3) + flags (3), got {tuple(x.feats.shape)}")
        vertices = x.feats[:, :3].float()
        flags = x.feats[:, 3:6] > 0.5
        return x, vertices, flags

    def forward_teacher(self, batch, train: bool):
        """Encode and decode along the ground-truth structure; returns (encoder out, decoder out, heads)."""
        x, vertices, flags = self._inputs(batch)
        enc = self._encode(x.replace(encode_shape_features(vertices, flags)), train)
        dec = self.decoder(enc.latent, SubdivisionGuide.from_encoder(enc))
        return enc, dec, self.decoder.heads(dec.out)

    def _losses(self, batch, train: bool):
        x, vertices, flags = self._inputs(batch)
        outputs = self.forward_teacher(batch, train)
        enc, dec, heads = outputs
        w = self.loss_weights
        terms: dict[str, torch.Tensor] = {}
        terms["vertex"] = F.mse_loss(heads.vertices, vertices)
        terms["flag"] = bce_fp32(heads.flag_logits, flags)
        subs = subdivision_losses(dec.subdivision_logits, [s.child_mask for s in dec.subdivisions])
        for i, l in enumerate(subs):
            terms[f"subdiv{i}"] = l
        terms["kl"] = kl_divergence(enc.mean, enc.logvar)
        loss = w["vertex"] * terms["vertex"] + w["flag"] * terms["flag"] + w["subdivision"] * sum(subs) + w["kl"] * terms["kl"]
        if self.render_cfg is not None:
            render_terms = self.render_losses(batch, dec.out, heads, flags)
            loss = loss + render_terms.pop("loss")
            terms.update(render_terms)
        terms["loss"] = loss
        return terms, outputs

    def render_losses(self, batch, out: sp.SparseTensor, heads, gt_flags: torch.Tensor) -> dict[str, torch.Tensor]:
        """Stage-2 render losses: decoded mesh (train-mode extraction, GT flags) vs the GT mesh."""
        cfg = self.render_cfg
        meshes = batch.get("meshes")
        if not meshes:
            raise ValueError("shape_vae render losses need the ground-truth meshes: set data.with_mesh=true")
        res = int(cfg["resolution"])
        n = len(meshes)
        cams = sample_training_cameras(
            n, self.step_generator(torch.device("cpu")), resolution=res, r_min=cfg["r_min"], r_max=cfg["r_max"]
        ).to(device=self.device)
        pred_meshes = ovoxel_meshes(decoded_ovoxels(out, heads, self.resolution, flags=gt_flags), train=True)
        preds, gts = [], []
        for b, (gt, (pv, pf)) in enumerate(zip(meshes, pred_meshes)):
            cam = cams[b : b + 1]
            with torch.no_grad():
                gts.append(_render_views(gt["vertices"].to(self.device).float(), gt["faces"].to(self.device),
                                         cam, res, cfg["normal_facing"], self.rasterizer(cfg["rasterizer"])))
            preds.append(_render_views(pv.float(), pf, cam, res, cfg["normal_facing"], self.rasterizer(cfg["rasterizer"])))
        cat = lambda maps, k: torch.cat([m[k] for m in maps], 0)  # noqa: E731
        pm, gm = cat(preds, "mask"), cat(gts, "mask")
        pd, gd = cat(preds, "depth"), cat(gts, "depth")
        if cfg["depth_normalize"]:
            pd, gd = pd / 2.0, gd / 2.0  # far − near = 2
        # normals in [−1, 1] → [0, 1] on covered pixels, 0 on background (as the official maps)
        pn = (cat(preds, "normal") * 0.5 + 0.5) * pm
        gn = (cat(gts, "normal") * 0.5 + 0.5) * gm
        terms = {"render_mask": F.l1_loss(pm, gm), "render_depth": F.l1_loss(pd, gd)}
        lp = self._lpips(cfg["lpips_pretrained"], cfg["lpips_path"]) if cfg["lpips"] else None
        normal_total, parts = _image_group(pn, gn, 1.0, cfg["ssim"], cfg["lpips"], lp)
        terms.update({f"render_normal_{k}": v for k, v in parts.items()})
        terms["loss"] = cfg["mask"] * terms["render_mask"] + cfg["depth"] * terms["render_depth"] + cfg["normal"] * normal_total
        return terms

    def _metrics(self, batch, outputs) -> dict[str, torch.Tensor]:
        """Teacher-forced flag/subdivision accuracy and the voxel IoU of the unguided (inference) decode."""
        x, vertices, flags = self._inputs(batch)
        enc, dec, heads = outputs
        metrics = {"flag_acc": binary_accuracy(heads.flag_logits, flags)}
        accs = [binary_accuracy(l, s.child_mask) for l, s in zip(dec.subdivision_logits, dec.subdivisions)]
        if accs:
            metrics["subdiv_acc"] = torch.stack(accs).mean()
        try:
            inferred = self.decoder(enc.latent, num_levels=self.decoder.num_levels, max_voxels=self.val_max_voxels)
            metrics["structure_iou"] = _coords_iou(inferred.structures[-1].coords, x.coords).to(self.device)
        except VoxelBudgetExceeded:
            metrics["structure_iou"] = torch.zeros((), device=self.device)
        return metrics

    @torch.no_grad()
    def reconstruct(self, batch, max_samples: int = 4) -> list[dict[str, Any]]:
        """Inference decode (predicted structure and flags) of the first ``max_samples`` samples."""
        keep = list(range(min(max_samples, batch["shape"].batch_size)))
        xs, vs, fs = self._inputs({"shape": batch["shape"].select(keep)})
        enc = self.encoder(xs.replace(encode_shape_features(vs, fs)), sample_posterior=False)
        try:
            dec = self.decoder(enc.latent, max_voxels=self.val_max_voxels)
        except VoxelBudgetExceeded as exc:
            log.warning("reconstruction skipped: %s", exc)
            return []
        heads = self.decoder.heads(dec.out)
        ovs = decoded_ovoxels(dec.out, heads, self.resolution)
        meshes = ovoxel_meshes(ovs, train=False)
        keys = list(batch.get("keys") or [f"sample{i}" for i in keep])
        gt = batch.get("meshes")
        out = []
        for i, (ov, (v, f)) in enumerate(zip(ovs, meshes)):
            sl = xs.layout[i]
            # the input O-Voxel's own mesh: what the representation keeps of the truth at this resolution
            truth = OVoxel(resolution=int(self.resolution), coords=xs.coords[sl, 1:].to(torch.int32),
                           dual_vertices=vs[sl], flags=fs[sl])
            rv, rf = ovoxel_to_mesh(truth)
            item = {"key": keys[i], "ovoxel": ov, "vertices": v, "faces": f,
                    "structure_iou": float(_coords_iou(ov.coords, truth.coords)),
                    "roundtrip_vertices": rv, "roundtrip_faces": rf}
            if gt:
                item["gt_vertices"], item["gt_faces"] = gt[i]["vertices"], gt[i]["faces"]
            out.append(item)
        return out


def _coords_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of two (N, 4) voxel sets."""
    both = torch.cat([a.to(torch.int64), b.to(torch.int64)], 0)
    _, inverse, counts = torch.unique(both, dim=0, return_inverse=True, return_counts=True)
    inter = int((counts > 1).sum())
    union = int(counts.numel())
    return torch.tensor(inter / max(union, 1))


# ==================================================================================================
@SYSTEMS.register("material_vae")
class MaterialVAE(SCVAESystem):
    """Material (PBR) SC-VAE: 6 channels in [−1, 1], decoded on the input's own structure.

    Args:
        loss: weights ``{l1, kl}``.
        render: ``None`` (stage 1) or the stage-2 render settings (keys of ``render`` in conf/system/material_vae_stage2.yaml).
        resolution: the O-Voxel grid size (for placing voxels in the normalised box when rendering).
        sample_posterior: see :class:`SCVAESystem` (conf/system/material_vae.yaml).
    """

    decoder_names = ("scvae_material_decoder",)

    def __init__(
        self,
        model: Mapping[str, Any],
        optimizer: Optional[Mapping[str, Any]] = None,
        scheduler: Optional[Mapping[str, Any]] = None,
        grad_checkpointing: Optional[bool] = None,
        seed: int = 0,
        expect_init_from: bool = False,
        val_max_voxels: int = 4_000_000,
        loss: Optional[Mapping[str, float]] = None,
        render: Optional[Mapping[str, Any]] = None,
        resolution: int = 256,
        sample_posterior: bool = True,
    ):
        super().__init__(model, optimizer, scheduler, grad_checkpointing, seed, expect_init_from, val_max_voxels,
                         sample_posterior)
        self.loss_weights = _merge(config_defaults("material_vae", "loss"), loss, "material_vae.loss")
        self.render_cfg = None if render is None else _merge(config_defaults("material_vae_stage2", "render"), render, "material_vae.render")
        self.resolution = int(resolution)

    def _inputs(self, batch) -> sp.SparseTensor:
        x = batch.get("material")
        if x is None:
            raise ValueError("material_vae needs batch['material']: set data.with_material=true")
        if x.feats.shape[1] != 6:
            raise ValueError(f"material batch must be (N, 6), got {tuple(x.feats.shape)}")
        return x.replace(x.feats.float())

    def forward_teacher(self, batch, train: bool):
        """Encode and decode on the input's own structure; returns (input, encoder out, decoder out)."""
        x = self._inputs(batch)
        enc = self._encode(x, train)
        dec = self.decoder(enc.latent, SubdivisionGuide.from_encoder(enc))
        return x, enc, dec

    def _losses(self, batch, train: bool):
        outputs = self.forward_teacher(batch, train)
        x, enc, dec = outputs
        w = self.loss_weights
        terms = {"l1": F.l1_loss(dec.out.feats.float(), x.feats), "kl": kl_divergence(enc.mean, enc.logvar)}
        loss = w["l1"] * terms["l1"] + w["kl"] * terms["kl"]
        if self.render_cfg is not None:
            render_terms = self.render_losses(batch, x, dec.out)
            loss = loss + render_terms.pop("loss")
            terms.update(render_terms)
        terms["loss"] = loss
        return terms, outputs

    def render_losses(self, batch, x: sp.SparseTensor, out: sp.SparseTensor) -> dict[str, torch.Tensor]:
        """Base-colour and metallic-roughness-alpha maps on the GT geometry: GT textures (or, for meshes
        without materials, the GT voxel attributes) vs the decoded voxels sampled trilinearly."""
        cfg = self.render_cfg
        meshes = batch.get("meshes")
        if not meshes:
            raise ValueError("material_vae render losses need the ground-truth meshes: set data.with_mesh=true")
        res = int(cfg["resolution"])
        cams = sample_training_cameras(
            len(meshes), self.step_generator(torch.device("cpu")), resolution=res, r_min=cfg["r_min"], r_max=cfg["r_max"]
        ).to(device=self.device)
        pred_maps, gt_maps = [], []
        for b, (sl, gt) in enumerate(zip(out.layout, meshes)):
            coords = out.coords[sl, 1:]
            pred_field = VoxelAttributes(coords, out.feats[sl].float() * 0.5 + 0.5, self.resolution)
            verts, faces, textured = _textured_mesh(gt, self.device)
            attrs = {"pred": pred_field}
            if textured is None:
                attrs["gt"] = VoxelAttributes(coords, x.feats[sl] * 0.5 + 0.5, self.resolution)
            maps = _render_material(verts, faces, cams[b : b + 1], res, attrs, textured, self.rasterizer(cfg["rasterizer"]))
            pred_maps.append(maps["pred"])
            gt_maps.append(maps["gt"])
        pred = torch.cat(pred_maps, 0)
        gt = torch.cat(gt_maps, 0).detach()
        lp = self._lpips(cfg["lpips_pretrained"], cfg["lpips_path"]) if cfg["lpips"] else None
        terms: dict[str, torch.Tensor] = {}
        total = pred.new_zeros(())
        for name, sl in (("base_color", slice(0, 3)), ("mra", slice(3, 6))):
            group, parts = _image_group(pred[:, sl], gt[:, sl], cfg["l1"], cfg["ssim"], cfg["lpips"], lp)
            total = total + group
            terms.update({f"render_{name}_{k}": v for k, v in parts.items()})
        terms["loss"] = cfg["weight"] * total
        return terms

    def _metrics(self, batch, outputs) -> dict[str, torch.Tensor]:
        x, enc, dec = outputs
        err = (dec.out.feats.float() * 0.5 - x.feats * 0.5).clamp(-1, 1)  # in [0, 1] units
        mse = err.square().mean()
        return {"psnr": -10.0 * torch.log10(mse.clamp_min(1e-10))}

    @torch.no_grad()
    def reconstruct(self, batch, max_samples: int = 4) -> list[dict[str, Any]]:
        """Decoded materials on the input structure (the material decoder is always guided)."""
        x = self._inputs(batch)
        keep = list(range(min(max_samples, x.batch_size)))
        xs = x.select(keep)
        enc = self.encoder(xs, sample_posterior=False)
        dec = self.decoder(enc.latent, SubdivisionGuide.from_encoder(enc))
        keys = list(batch.get("keys") or [f"sample{i}" for i in keep])
        shape = batch.get("shape")
        shape = shape.select(keep) if shape is not None else None
        out = []
        for i, sl in enumerate(dec.out.layout):
            item = {"key": keys[i], "coords": dec.out.coords[sl, 1:], "attrs": (dec.out.feats[sl].float() * 0.5 + 0.5).clamp(0, 1)}
            if shape is not None:
                item["shape"] = shape.feats[shape.layout[i]]
            if batch.get("meshes"):
                item["gt_vertices"], item["gt_faces"] = batch["meshes"][i]["vertices"], batch["meshes"][i]["faces"]
            out.append(item)
        return out


def _textured_mesh(mesh: Mapping[str, Any], device):
    """``(vertices, faces, textured)`` of a batch mesh: the geometry to rasterize and the
    :class:`~trellis2.render.TexturedMesh` giving its ground-truth material maps (None without materials).

    The shard's mesh (per-corner UVs, so texture seams survive vertex welding) becomes an
    :class:`~trellis2.ovoxel.Asset` and then the renderer's mesh through the project's one conversion,
    :func:`trellis2.render.textured_mesh_from_asset`; the geometry rasterized is that mesh's, so triangle ids
    and barycentrics index its attributes directly."""
    materials = mesh.get("materials")
    if not materials or "face_material" not in mesh:
        return mesh["vertices"].to(device).float(), mesh["faces"].to(device), None
    has_texture = any(m.get(t) is not None for m in materials for t in ("base_color_texture", "metallic_roughness_texture"))
    face_uvs = mesh.get("face_uvs")
    if has_texture and face_uvs is None:
        log.warning("material_vae: a textured ground-truth mesh has no UVs; using the ground-truth "
                    "voxel attributes as the render target")
        return mesh["vertices"].to(device).float(), mesh["faces"].to(device), None
    asset = Asset(
        vertices=np.asarray(torch.as_tensor(mesh["vertices"]).cpu(), dtype=np.float32),
        faces=np.asarray(torch.as_tensor(mesh["faces"]).cpu(), dtype=np.int64),
        face_material=np.asarray(torch.as_tensor(mesh["face_material"]).cpu(), dtype=np.int64),
        materials=[Material(**{k: _material_value(k, v) for k, v in m.items() if k in _MATERIAL_FIELDS}) for m in materials],
        face_uvs=None if face_uvs is None else np.asarray(torch.as_tensor(face_uvs).cpu(), dtype=np.float32),
    )
    textured = textured_mesh_from_asset(asset).to(device)
    return textured.vertices, textured.faces, textured


_MATERIAL_FIELDS = {f.name for f in dataclasses.fields(Material)}


def _material_value(key: str, value):
    """A shard's stored material entry as the :class:`~trellis2.ovoxel.Material` field it came from."""
    if key == "wrap" and isinstance(value, str):  # stored as "S,T" (trellis2.data.stages)
        return tuple(value.split(","))
    if isinstance(value, torch.Tensor):
        value = value.cpu().numpy()
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return value.item()
    return value


def _render_material(verts, faces, camera, res, attrs, textured, rasterizer) -> dict[str, torch.Tensor]:
    """(1, 6, H, W) ``pred`` and ``gt`` maps (base colour 3, metallic, roughness, alpha)."""
    maps = render_mesh(verts, faces, camera, res, attrs, antialias=False, backend=rasterizer, return_rast=textured is not None)
    out = {"pred": maps["pred"]}
    if textured is None:
        out["gt"] = maps["gt"]
    else:
        rast = maps["rast"]
        with torch.no_grad():
            ev = textured.evaluate(rast)
            packed = torch.cat([ev["base_color"], ev["metallic"], ev["roughness"], ev["alpha"]], 1)
            out["gt"] = rast.to_dense(packed).permute(0, 3, 1, 2)
    return out
