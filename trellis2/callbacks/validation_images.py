"""Images a system makes during validation, sent to the loggers by a callback.

A system puts ``{key: (H, W, 3) uint8 image}`` into ``pl_module.validation_images`` while it validates (e.g.
``ss_flow``: true | generated occupancies); after each validation run this callback sends them to every logger
that takes images (:func:`~trellis2.callbacks.image_log.log_image`) on rank 0 and empties the dict. Systems stay
free of logger specifics (and of the callbacks package).
"""

from __future__ import annotations

from lightning.pytorch.callbacks import Callback

from trellis2.registry import CALLBACKS

from .image_log import log_image

__all__ = ["ValidationImages"]


@CALLBACKS.register("validation_images")
class ValidationImages(Callback):
    """Log ``pl_module.validation_images`` after every validation run (sanity checks skipped)."""

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        images = getattr(pl_module, "validation_images", None)
        if not images:
            return
        if trainer.is_global_zero and not trainer.sanity_checking:
            for key, image in images.items():
                log_image(trainer, key, image)
        images.clear()
