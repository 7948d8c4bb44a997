"""Sparse-structure VAE training system ``ss_vae`` (LightningModule).

Holds ``self.encoder`` and ``self.decoder`` (MODELS ``ss_vae_encoder`` / ``ss_vae_decoder``, built from
``model: {encoder: {...}, decoder: {...}}``) and trains them on the dense occupancy batches of the
``occupancy`` data module (``batch["occupancy"]``: (B, 1, 64, 64, 64) in {0, 1}).

Loss (the official ``SparseStructureVaeTrainer`` with the TRELLIS v1 config ``ss_vae_conv3d_16l8_fp16``;
the weights live in ``conf/system/ss_vae.yaml``): encode with a posterior sample, decode to logits,

* ``dice`` (official choice): ``1 − (2·Σ p·y + 1) / (Σ p + Σ y + 1)`` with p = sigmoid(logits), the
  sums running over the whole batch (one soft-Dice term per batch, smoothing 1);
  ``bce`` (mean BCE on the logits) and ``l1`` (mean |p − y|) are the official alternatives;
  ``dice_bce`` (not official) is the sum of the soft Dice and the mean BCE: the BCE gradient ``p − y`` does
  not vanish on confidently wrong cells, so a large learning rate cannot park the Dice in its dead
  all-one-sign state, and it fits short CPU runs faster (``tests/systems/test_ss_vae_overfit.py``);
* ``kl = 0.5·mean(μ² + e^logvar − logvar − 1)`` over all latent entries, weighted by ``loss.kl``
  (official ``lambda_kl`` 1e-3).

The loss weights come from a TRELLIS v1 configuration (TRELLIS.2 reuses that VAE frozen and ships no
SS-VAE training config); that TRELLIS.2 trained it the same way is an assumption. The loss and the KL
are computed in fp32 whatever the autocast precision.

Validation logs the losses on the posterior mean and ``val/iou``: the per-sample IoU of the decoded
occupancy (``logit > 0``) with the input, averaged over samples (an empty union counts as IoU 1).
:meth:`SSVAESystem.reconstruction_image` draws inputs and their reconstructions (depth-shaded
projections along x, y and z) as one (H, W, 3) uint8 image, for an image logger.

``init_from`` takes a trellis2 checkpoint, ``{encoder: <file>, decoder: <file>}``, or the official
per-network files (``ss_enc_conv3d_16l8_fp16.safetensors`` and ``ss_dec_...``) as one path or a list:
each file goes to the network whose parameter names *and shapes* it matches (the two official files share
their key names).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import torch
import torch.nn.functional as F

from trellis2.models.loading import load_model
from trellis2.models.losses import kl_divergence
from trellis2.models.weights import LoadReport, load_state_dict_tolerant
from trellis2.registry import SYSTEMS
from trellis2.systems.base import TrainingSystem, _read_init_file

__all__ = ["SSVAESystem", "LOSS_TYPES", "occupancy_losses", "occupancy_iou", "occupancy_views"]

LOSS_TYPES = ("dice", "bce", "l1", "dice_bce")


def occupancy_losses(logits: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """The reconstruction term ``kind`` ∈ :data:`LOSS_TYPES` of logits vs a {0, 1} target (fp32): the official
    ``dice``, ``bce``, ``l1``, and ``dice_bce`` = ``dice`` + ``bce``."""
    logits, target = logits.float(), target.float()
    if kind == "dice":
        p = torch.sigmoid(logits)
        return 1.0 - (2.0 * (p * target).sum() + 1.0) / (p.sum() + target.sum() + 1.0)
    if kind == "bce":
        return F.binary_cross_entropy_with_logits(logits, target)
    if kind == "l1":
        return F.l1_loss(torch.sigmoid(logits), target)
    if kind == "dice_bce":
        return occupancy_losses(logits, target, "dice") + occupancy_losses(logits, target, "bce")
    raise ValueError(f"ss_vae: unknown loss type {kind!r}; known: {', '.join(LOSS_TYPES)}")


def occupancy_iou(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B,) IoU of boolean occupancies (B, ...) per sample; an empty union gives 1."""
    p, t = pred.bool().flatten(1), target.bool().flatten(1)
    inter = (p & t).sum(1).double()
    union = (p | t).sum(1).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union)).float()


def occupancy_views(occ: torch.Tensor) -> np.ndarray:
    """(G, 3G) float in [0, 1]: depth-shaded projections of a (G, G, G) occupancy along x, y and z
    (1 = the nearest cell, 0 = empty line of sight)."""
    occ = occ.bool().cpu()
    g = occ.shape[0]
    views = []
    for axis in range(3):
        o = occ.movedim(axis, 0)  # depth first
        hit = o.any(0)
        first = torch.argmax(o.to(torch.uint8), dim=0).float()
        views.append(torch.where(hit, 1.0 - 0.75 * first / max(g - 1, 1), torch.zeros_like(first)))
    return torch.cat(views, 1).numpy()


@SYSTEMS.register("ss_vae")
class SSVAESystem(TrainingSystem):
    """Sparse-structure VAE. See the module docstring for the losses and metrics.

    Args:
        model: ``{encoder: {name: ss_vae_encoder, ...}, decoder: {name: ss_vae_decoder, ...}}``.
        loss: ``{type: dice | bce | l1 | dice_bce, kl: <weight>}``.
        sample_posterior: decode a posterior sample in training (official); False decodes the posterior
            mean, the latent that :meth:`reconstruct` and the SS flow use (a deterministic fit; the KL then
            only holds the means near 0). Validation always decodes the mean.
        Other arguments: see :class:`~trellis2.systems.base.TrainingSystem`.
    """

    def __init__(self, model: Mapping[str, Any], loss: Mapping[str, Any], optimizer: Optional[Mapping[str, Any]] = None,
                 scheduler: Optional[Mapping[str, Any]] = None, grad_checkpointing: Optional[bool] = None,
                 seed: int = 0, sample_posterior: bool = True):
        super().__init__(model, optimizer, scheduler, grad_checkpointing, seed)
        self.sample_posterior = bool(sample_posterior)
        for part in ("encoder", "decoder"):
            if not isinstance(self.model_config.get(part), Mapping):
                raise ValueError(f"ss_vae: model needs an `{part}` sub-config with a MODELS name")
        loss = dict(loss)
        if set(loss) != {"type", "kl"}:
            raise ValueError(f"ss_vae.loss needs exactly the keys ['kl', 'type'], got {sorted(loss)}")
        if loss["type"] not in LOSS_TYPES:
            raise ValueError(f"ss_vae.loss.type: unknown {loss['type']!r}; known: {', '.join(LOSS_TYPES)}")
        self.loss_type, self.kl_weight = str(loss["type"]), float(loss["kl"])
        self.encoder = load_model(self.model_config["encoder"], what="encoder")
        self.decoder = load_model(self.model_config["decoder"], what="decoder")
        if self.encoder.latent_channels != self.decoder.latent_channels:
            raise ValueError(f"encoder latent_channels ({self.encoder.latent_channels}) != decoder latent_channels "
                             f"({self.decoder.latent_channels})")

    # --- spine hooks ------------------------------------------------------------------------------
    def exportable_modules(self):
        return {"encoder": (self.encoder, self.model_config["encoder"]),
                "decoder": (self.decoder, self.model_config["decoder"])}

    def load_initial_weights(self, source, *, use_ema: bool = True) -> LoadReport:
        """As the base class, plus official per-network weight files (one path or a list), each placed
        on the network whose names and shapes it matches."""
        if isinstance(source, (list, tuple)):
            report = LoadReport()
            for item in source:
                report.merge(self.load_initial_weights(item, use_ema=use_ema))
            return report
        if not isinstance(source, Mapping):
            checkpoint, state = _read_init_file(Path(source))
            if checkpoint is None:
                name = self._network_of(state, Path(source))
                module = self.exportable_modules()[name][0]
                report = LoadReport()
                report.merge(load_state_dict_tolerant(module, state), prefix=f"{name}.")
                return report
        return super().load_initial_weights(source, use_ema=use_ema)

    def _network_of(self, state: Mapping[str, torch.Tensor], path: Path) -> str:
        fits = []
        for name, (module, _) in self.exportable_modules().items():
            own = module.state_dict()
            if set(state) == set(own) and all(tuple(state[k].shape) == tuple(own[k].shape) for k in own):
                fits.append(name)
        if len(fits) != 1:
            raise ValueError(f"init_from: {path} matches {'none' if not fits else 'both'} of the SS VAE networks by "
                             "parameter names and shapes; pass {encoder: <file>, decoder: <file>} instead")
        return fits[0]

    # --- forward / losses -------------------------------------------------------------------------
    def _occupancy(self, batch: Mapping[str, Any]) -> torch.Tensor:
        x = batch.get("occupancy")
        if x is None:
            raise ValueError("ss_vae needs batch['occupancy'] (B, 1, G, G, G): use the `occupancy` data module")
        if x.dim() != 5 or x.shape[1] != self.encoder.in_channels:
            raise ValueError(f"batch['occupancy'] must be (B, {self.encoder.in_channels}, G, G, G), got {tuple(x.shape)}")
        return x.float()

    def forward(self, x: torch.Tensor, sample_posterior: bool = False, generator: Optional[torch.Generator] = None):
        """``(logits, encoder output)`` of an occupancy batch. The posterior sample draws its noise from
        ``generator``, by default :meth:`step_generator` (fresh per optimizer step inside a Trainer; outside
        one ``global_step`` stays 0, so a loop of its own passes a generator to get fresh noise per step)."""
        if sample_posterior and generator is None:
            generator = self.step_generator(x.device)
        enc = self.encoder(x, sample_posterior=sample_posterior, generator=generator if sample_posterior else None)
        return self.decoder(enc.latent), enc

    def compute_losses(self, batch: Mapping[str, Any], train: bool,
                       generator: Optional[torch.Generator] = None) -> dict[str, torch.Tensor]:
        """Loss terms and the weighted total ``loss`` (``train`` with ``sample_posterior``: decode a posterior
        sample, its noise drawn from ``generator``, by default :meth:`step_generator`; else the mean)."""
        return self._losses(self._occupancy(batch), train, generator)[0]

    def _losses(self, x: torch.Tensor, train: bool, generator: Optional[torch.Generator] = None):
        logits, enc = self(x, sample_posterior=train and self.sample_posterior, generator=generator)
        terms = {self.loss_type: occupancy_losses(logits, x, self.loss_type), "kl": kl_divergence(enc.mean, enc.logvar)}
        terms["loss"] = terms[self.loss_type] + self.kl_weight * terms["kl"]
        return terms, logits

    def _log_terms(self, prefix: str, terms: Mapping[str, torch.Tensor], batch_size: int, on_step: bool) -> None:
        values = {f"{prefix}/{k}": v.detach().float() for k, v in terms.items() if k != "loss"}
        self.log_dict(values, on_step=on_step, on_epoch=not on_step, batch_size=batch_size, sync_dist=not on_step)
        self.log(f"{prefix}/loss", terms["loss"].detach().float(), on_step=on_step, on_epoch=not on_step,
                 prog_bar=True, batch_size=batch_size, sync_dist=not on_step)

    def training_step(self, batch, batch_idx):
        x = self._occupancy(batch)
        terms, _ = self._losses(x, train=True)
        self._log_terms("train", terms, x.shape[0], on_step=True)
        return terms["loss"]

    def validation_step(self, batch, batch_idx):
        if batch.get("is_padding"):
            return
        x = self._occupancy(batch)
        with torch.no_grad():
            terms, logits = self._losses(x, train=False)
            terms["iou"] = occupancy_iou(logits > 0, x > 0.5).mean()
        self._log_terms("val", terms, x.shape[0], on_step=False)

    # --- inspection -------------------------------------------------------------------------------
    @torch.no_grad()
    def reconstruct(self, occupancy: torch.Tensor) -> torch.Tensor:
        """Boolean occupancy decoded from the posterior mean of ``occupancy`` (B, 1, G, G, G)."""
        logits, _ = self(occupancy.float(), sample_posterior=False)
        return logits > 0

    @staticmethod
    def reconstruction_image(x: torch.Tensor, recon: torch.Tensor, max_samples: int = 4) -> np.ndarray:
        """(n·G, 6·G, 3) uint8: per row one sample, its input (left) and reconstruction (right) views."""
        n = min(int(max_samples), x.shape[0])
        rows = [np.concatenate([occupancy_views(x[i, 0] > 0.5), occupancy_views(recon[i, 0])], 1) for i in range(n)]
        img = (np.concatenate(rows, 0) * 255).round().astype(np.uint8)
        return np.repeat(img[:, :, None], 3, axis=2)
