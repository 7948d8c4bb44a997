"""Images to every logger that takes them (shared by the callbacks that log pictures)."""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

CAPTION_HEIGHT = 14


def caption(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with a black strip of ``CAPTION_HEIGHT`` pixels on top holding ``text``."""
    from PIL import Image, ImageDraw

    strip = Image.new("RGB", (image.shape[1], CAPTION_HEIGHT), (0, 0, 0))
    ImageDraw.Draw(strip).text((3, 1), text, fill=(255, 255, 255))
    return np.concatenate([np.asarray(strip, dtype=np.uint8), image], 0)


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
