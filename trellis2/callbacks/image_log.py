"""Images to every logger that takes them (shared by the callbacks that log pictures)."""

from __future__ import annotations

import logging

import numpy as np
from lightning.pytorch import Callback

from trellis2.registry import CALLBACKS

log = logging.getLogger(__name__)


def log_image(trainer, key: str, image: np.ndarray) -> None:
    """Send an (H, W, 3) uint8 image to each of the trainer's loggers that can take images (wandb-style
    ``log_image`` or TensorBoard's ``add_image``); loggers without image support are skipped."""
    for logger in trainer.loggers:
        try:
            if hasattr(logger, "log_image"):
                logger.log_image(key=key, images=[image], step=trainer.global_step)
            elif hasattr(getattr(logger, "experiment", None), "add_image"):
                logger.experiment.add_image(key, image, trainer.global_step, dataformats="HWC")
        except Exception as exc:  # noqa: BLE001 - a logger that cannot take images must not stop training
            log.debug("logger %s did not take image %s: %s", type(logger).__name__, key, exc)


@CALLBACKS.register("validation_images")
class ValidationImages(Callback):
    """Sends the images a system made during validation to the loggers (rank 0), after each validation run.

    Contract: a system that draws validation pictures keeps them in ``validation_images`` (a dict
    ``{key: (H, W, 3) uint8}``, filled in ``validation_step``); the callback logs and clears it."""

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        images = getattr(pl_module, "validation_images", None) or {}
        if trainer.is_global_zero:
            for key, image in images.items():
                log_image(trainer, key, image)
        images.clear()
