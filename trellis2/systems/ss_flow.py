"""Image-conditioned sparse-structure flow ``ss_flow`` (official ``ss_flow_img_dit_1_3B_64_bf16``).

Data: the SS latent of each asset — ``batch["ss"]`` (B, 8, 16, 16, 16), pre-encoded and stored un-normalised
as the official ``ss_latents``, or ``batch["occupancy"]`` (B, 1, 64, 64, 64), encoded here with the frozen SS
VAE encoder (posterior mean) — normalised per channel with ``latent_stats`` (``null``: the identity, as the
official SS flow), and one prompt view per asset: ``batch["image"]`` (B, 3, S, S), the premultiplied training
crop that the frozen image conditioner (DINOv3, 1029 tokens at 512 px) encodes on the fly, or pre-computed
tokens ``batch["cond"]`` (B, N, C) (``tools/encode_views.py``).

Training (official): ``t ~ logitNormal(1, 1)``, x_t = (1 − t)·x0 + (σ + (1 − σ)·t)·ε, the DiT predicts
``v = (1 − σ)·ε − x0`` from (x_t, 1000·t, cond), MSE averaged over all elements; per sample, with probability
0.1, the condition is replaced by zeros (CFG dropout). The loss is also logged in 10 t-bins. AdamW lr 1e-4,
betas (0.9, 0.95), wd 0.01, EMA 0.9999 and adaptive clipping come from the config and the callbacks.

Validation: the loss at fixed draws, and for the first ``val_samples`` samples of the first validation batch
a generation with the official SS sampler (Euler, 12 steps, CFG w 7.5, rescale φ 0.7, interval [0.6, 1],
``rescale_t`` 5) from noise and the sample's condition; the de-normalised latent goes through the frozen SS
VAE decoder, ``logit > 0`` is the occupancy and ``val/iou`` its IoU with the true occupancy (the batch's
``occupancy``, or the decoded true latent when the batch holds latents only), and an image of the true and
generated occupancies (depth-shaded x/y/z projections) in ``validation_images``, which the
``validation_images`` callback sends to every logger that takes images.

Frozen parts (conditioner, SS VAE) are not trainable, never in train mode and not in the checkpoints: they
are rebuilt from their own weights (``ss_vae.encoder_weights`` / ``decoder_weights``: a safetensors file —
the official ``ss_{enc,dec}_conv3d_16l8_fp16.safetensors`` or an exported module — and the conditioner's
model directory). Only ``self.model`` (the DiT) is trained, averaged by the EMA and exported; ``init_from``
takes the official ``ss_flow_img_dit_1_3B_64_bf16.safetensors`` directly (same key names).
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, Optional

import numpy as np
import torch

from trellis2.flow.normalization import LatentNormalization
from trellis2.models.conditioners import build_conditioner
from trellis2.registry import SYSTEMS
from trellis2.systems.flow import (FlowInputs, FlowMatchingSystem, FrozenModules, conditioner_tokens,
                                   load_frozen_module)
from trellis2.systems.ss_vae import occupancy_iou, occupancy_views

__all__ = ["SSFlowSystem"]

log = logging.getLogger(__name__)


@SYSTEMS.register("ss_flow")
class SSFlowSystem(FlowMatchingSystem):
    """Image-conditioned SS flow: :class:`~trellis2.systems.flow.FlowMatchingSystem` (t sampler, CFG dropout,
    velocity MSE with per-t-bin logs, the sampler) on SS latents and conditioner tokens. See the module docstring.

    Args:
        model: the DiT config (``{name: ss_flow, ...}``).
        conditioner: ``{name: dinov3 | dinov2, model: <dir or repo id>, image_size, ...}`` or ``None`` when the
            data carries pre-computed ``cond`` tokens.
        ss_vae: ``{encoder: <MODELS config> | None, decoder: <MODELS config> | None, encoder_weights,
            decoder_weights}`` (files; the encoder is needed for ``occupancy`` batches, the decoder for the
            validation IoU).
        latent_stats: ``{mean, std}`` per latent channel (or one number each), or ``None`` (official).
        val_samples: samples of the first validation batch generated for ``val/iou`` (0: none).
        log_images: of those, how many go into the validation image (0: none).
        Other arguments (``timestep_sampler``, ``p_uncond``, ``sampler``, ``sigma_min``, ...): see
        :class:`~trellis2.systems.flow.FlowMatchingSystem`.
    """

    def __init__(self, model: Mapping[str, Any], conditioner: Optional[Mapping[str, Any]] = None,
                 ss_vae: Optional[Mapping[str, Any]] = None, latent_stats: Optional[Mapping[str, Any]] = None,
                 val_samples: int = 0, log_images: int = 0, **flow: Any):
        super().__init__(model, **flow)
        ss_vae = dict(ss_vae or {})
        unknown = set(ss_vae) - {"encoder", "decoder", "encoder_weights", "decoder_weights"}
        if unknown:
            raise ValueError(f"ss_flow.ss_vae: unknown keys {sorted(unknown)}; known: encoder, decoder, "
                             "encoder_weights, decoder_weights")
        self.frozen = FrozenModules(
            conditioner=None if conditioner is None else build_conditioner(dict(conditioner)),
            encoder=load_frozen_module(ss_vae.get("encoder"), ss_vae.get("encoder_weights"), "ss_flow: SS VAE encoder",
                                       export="encoder"),
            decoder=load_frozen_module(ss_vae.get("decoder"), ss_vae.get("decoder_weights"), "ss_flow: SS VAE decoder"),
        )
        stats = dict(latent_stats or {})
        if set(stats) - {"mean", "std"}:
            raise ValueError(f"ss_flow.latent_stats takes mean and std, got {sorted(stats)}")
        self.normalization = LatentNormalization(self.model.in_channels, stats.get("mean"), stats.get("std"))
        self.val_samples, self.log_images = int(val_samples), int(log_images)
        self.validation_images: dict[str, np.ndarray] = {}  # logged by the `validation_images` callback

    # --- inputs ---------------------------------------------------------------------------------------
    def latents(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Normalised SS latents x0 (B, C, r, r, r) of a batch (``ss`` latents or encoded ``occupancy``)."""
        if "ss" in batch:
            z = batch["ss"].float()
        elif "occupancy" in batch:
            encoder = self.frozen.get("encoder")
            if encoder is None:
                raise ValueError("ss_flow: the batch holds `occupancy` but no ss_vae.encoder is configured")
            with torch.no_grad():
                z = encoder(batch["occupancy"].float(), sample_posterior=False).mean.float()
        else:
            raise KeyError(f"ss_flow: a batch needs `ss` latents or an `occupancy` grid, got {sorted(batch)}")
        expected = (self.model.in_channels,) + (self.model.resolution,) * 3
        if tuple(z.shape[1:]) != expected:
            raise ValueError(f"ss_flow: latents of shape {tuple(z.shape[1:])}, the model takes {expected}")
        return self.normalization.normalize(z)

    def condition(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Conditioner tokens (B, N, C): pre-computed ``cond`` or the conditioner on ``image``."""
        return conditioner_tokens(batch, self.frozen.get("conditioner"), "ss_flow")

    def flow_inputs(self, batch: Mapping[str, Any]) -> FlowInputs:
        return FlowInputs(self.latents(batch), self.condition(batch))

    # --- validation -----------------------------------------------------------------------------------
    def generates_in_validation(self) -> bool:
        return self.val_samples > 0 and self.frozen.get("decoder") is not None

    def validate_generation(self, batch: Mapping[str, Any], inputs: FlowInputs) -> None:
        n = min(self.val_samples, inputs.x0.shape[0])
        gen = torch.Generator(device=inputs.x0.device).manual_seed(self.seed)
        generated = self.generate(inputs.cond[:n], generator=gen)
        truth = self.true_occupancy(batch, inputs.x0)[:n]
        self.log("val/iou", occupancy_iou(generated, truth).mean(), on_epoch=True, batch_size=n, sync_dist=True)
        if self.log_images:
            self.validation_images["val/ss_generated"] = self.occupancy_image(truth, generated)

    # --- generation -----------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_latents(self, cond: torch.Tensor, generator: Optional[torch.Generator] = None,
                       **overrides: Any) -> torch.Tensor:
        """De-normalised SS latents (B, C, r, r, r) sampled for ``cond`` with the configured sampler
        (``overrides`` replace its parameters, e.g. ``steps=50``); the null condition is zeros."""
        r, c = self.model.resolution, self.model.in_channels
        noise = torch.randn((cond.shape[0], c, r, r, r), generator=generator,
                            device=generator.device if generator is not None else cond.device).to(cond.device)
        was_training = self.model.training
        self.model.eval()
        try:
            out = self.sample(noise, cond, **overrides)
        finally:
            self.model.train(was_training)
        return self.normalization.denormalize(out.samples.float())

    @torch.no_grad()
    def decode_occupancy(self, latents: torch.Tensor) -> torch.Tensor:
        """Boolean occupancy (B, 1, G, G, G) = SS decoder logits > 0."""
        decoder = self.frozen.get("decoder")
        if decoder is None:
            raise ValueError("ss_flow: decoding occupancies needs ss_vae.decoder")
        return decoder(latents) > 0

    @torch.no_grad()
    def generate(self, cond: torch.Tensor, generator: Optional[torch.Generator] = None, **overrides: Any) -> torch.Tensor:
        """Occupancies generated for ``cond`` (sampler → de-normalise → SS decoder → logit > 0)."""
        return self.decode_occupancy(self.sample_latents(cond, generator, **overrides))

    def true_occupancy(self, batch: Mapping[str, Any], x0: torch.Tensor) -> torch.Tensor:
        if "occupancy" in batch:
            return batch["occupancy"] > 0.5
        return self.decode_occupancy(self.normalization.denormalize(x0))

    def occupancy_image(self, truth: torch.Tensor, generated: torch.Tensor) -> np.ndarray:
        """(n·G, 6·G, 3) uint8: per row a sample, its true (left) and generated (right) occupancy views."""
        n = min(self.log_images, truth.shape[0])
        rows = [np.concatenate([occupancy_views(truth[i, 0]), occupancy_views(generated[i, 0])], 1) for i in range(n)]
        img = (np.concatenate(rows, 0) * 255).round().astype(np.uint8)
        return np.repeat(img[:, :, None], 3, axis=2)
