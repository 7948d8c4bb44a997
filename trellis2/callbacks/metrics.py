"""Evaluation metrics during training: the paper's protocol on a fixed validation subset every K steps.

Every ``every_n_steps`` optimizer steps (and optionally at the end of training) the callback asks the
system for inference reconstructions of a fixed set of validation samples — the first ``num_samples``
samples of the validation dataloader, gathered once and kept — and updates the chosen metrics of
:data:`trellis2.registry.METRICS` (``torchmetrics`` objects: they accumulate per asset and sum across
ranks, so every rank must run the callback, each on its own validation shard), then logs
``<prefix><metric>`` (e.g. ``eval/md``, ``eval/cd_f1``, ``eval/normal_psnr``) and a normal-map grid image
(reconstruction above ground truth, first sample) to the loggers that take images.

System protocol (the one ``scvae_reconstruction`` uses): ``system.reconstruct(batch, max_samples)``
returns a list of dicts; shape reconstructions carry ``vertices``, ``faces`` and, from the batch,
``gt_vertices``, ``gt_faces`` (normalised ground-truth mesh): they feed the mesh metrics
(``mesh_distance``, ``outer_chamfer``, ``normal_maps``). Material reconstructions carry ``coords``
(N, 3) at ``system.resolution``, decoded ``attrs`` (N, 6) in [0, 1] and ``gt_vertices``/``gt_faces``;
with ``gt_attrs`` (the input voxel attributes, same layout) they feed ``material_maps``: both attribute
sets rendered on the ground-truth mesh from the 4 evaluation views, so only the VAE's error is measured.
Other items are skipped.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities.model_helpers import is_overridden

from trellis2.registry import CALLBACKS, METRICS

from .image_log import log_image
from trellis2.metrics import voxel_material_images

__all__ = ["ReconstructionMetrics", "DEFAULT_METRIC_ARGS"]

log = logging.getLogger(__name__)

# The paper's point counts are 1 M; during training a smaller, still seeded, subset keeps this cheap.
DEFAULT_METRIC_ARGS: dict[str, dict[str, Any]] = {
    "mesh_distance": {"n_points": 200_000},
    "outer_chamfer": {"n_points": 200_000, "resolution": 128},
    "normal_maps": {"resolution": 512, "lpips": "auto"},
    "material_maps": {"lpips": "auto"},
}
MESH_METRICS = ("mesh_distance", "outer_chamfer", "normal_maps")
MATERIAL_METRICS = ("material_maps",)


def _as_in_a_step(trainer, pl_module, batch: Any) -> Any:
    """A loader batch as a step receives it: Lightning's three transfer hooks, each the data module's where
    it overrides the hook (e.g. the O-Voxel data module materialising sparse tensors on the device)."""
    datamodule = getattr(trainer, "datamodule", None)

    def hook(name: str):
        owner = datamodule if datamodule is not None and is_overridden(name, datamodule) else pl_module
        return getattr(owner, name)

    batch = hook("on_before_batch_transfer")(batch, 0)
    batch = hook("transfer_batch_to_device")(batch, pl_module.device, 0)
    return hook("on_after_batch_transfer")(batch, 0)


def _batch_size(batch: Any) -> int:
    if isinstance(batch, Mapping):
        for key in ("keys", "meshes"):
            if key in batch and batch[key] is not None:
                return len(batch[key])
    raise TypeError("reconstruction_metrics: validation batches must be dicts with 'keys' or 'meshes'")


@CALLBACKS.register("reconstruction_metrics")
class ReconstructionMetrics(Callback):
    """Run evaluation metrics on a fixed validation subset every ``every_n_steps`` steps.

    Args:
        every_n_steps: optimizer steps between evaluations (> 0).
        num_samples: validation samples in the fixed subset (per rank).
        metrics: any of ``mesh_distance``, ``outer_chamfer``, ``normal_maps`` (shape reconstructions) and
            ``material_maps`` (material reconstructions; ``metric_args["material_maps"]["image_size"]``).
        metric_args: per-metric keyword arguments, merged over :data:`DEFAULT_METRIC_ARGS`.
        prefix: logged names are ``prefix + key``.
        log_images: log the normal-map grid of the first sample (needs ``normal_maps``).
        at_train_end: also evaluate when training ends.
        at_train_start: also evaluate before the first step of a run that starts at step 0 (the
            initial weights: e.g. where a fine-tune starts from); the run summary then holds both.
    """

    def __init__(self, every_n_steps: int = 1000, num_samples: int = 8,
                 metrics: Sequence[str] = ("mesh_distance", "outer_chamfer", "normal_maps"),
                 metric_args: Optional[Mapping[str, Mapping[str, Any]]] = None, prefix: str = "eval/",
                 log_images: bool = True, at_train_end: bool = False, at_train_start: bool = False):
        if every_n_steps < 1 or num_samples < 1:
            raise ValueError("reconstruction_metrics: every_n_steps and num_samples must be >= 1")
        unknown = [m for m in metrics if m not in MESH_METRICS + MATERIAL_METRICS]
        if unknown:
            raise ValueError(
                f"reconstruction_metrics: unknown metrics {unknown}; known: {', '.join(MESH_METRICS + MATERIAL_METRICS)}"
            )
        self.every_n_steps, self.num_samples = int(every_n_steps), int(num_samples)
        self.metric_names = list(metrics)
        self.metric_args = {k: dict(v) for k, v in DEFAULT_METRIC_ARGS.items()}
        for name, kwargs in (metric_args or {}).items():
            self.metric_args.setdefault(name, {}).update(kwargs)
        self.prefix, self.log_images, self.at_train_end = prefix, bool(log_images), bool(at_train_end)
        self.at_train_start = bool(at_train_start)
        self.start_results: dict[str, float] = {}
        self._metrics: Optional[dict[str, Any]] = None
        self._subset: Optional[list[Any]] = None
        self._last_step = -1
        self.last_results: dict[str, float] = {}

    # --- the fixed subset and the metric objects ---------------------------------------------------
    def _gather_subset(self, trainer) -> list[Any]:
        loaders = trainer.val_dataloaders
        if loaders is None and trainer.datamodule is not None:
            loaders = trainer.datamodule.val_dataloader()
        if loaders is None:
            raise RuntimeError("reconstruction_metrics needs a validation dataloader")
        loader = loaders[0] if isinstance(loaders, (list, tuple)) else loaders
        subset, count = [], 0
        for batch in loader:
            if isinstance(batch, Mapping) and batch.get("is_padding"):
                continue
            subset.append(batch)
            count += _batch_size(batch)
            if count >= self.num_samples:
                break
        if not subset:
            log.warning("reconstruction_metrics: the validation dataloader yielded no batch on this rank")
        return subset

    # --- hooks ---------------------------------------------------------------------------------------
    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step > 0 and step % self.every_n_steps == 0 and step != self._last_step:
            self.evaluate(trainer, pl_module)

    def on_train_start(self, trainer, pl_module) -> None:
        if self.at_train_start and trainer.global_step == 0:
            self.start_results = self.evaluate(trainer, pl_module)

    def on_train_end(self, trainer, pl_module) -> None:
        if self.at_train_end and trainer.global_step != self._last_step:
            self.evaluate(trainer, pl_module)

    def summary(self) -> dict[str, Any]:
        """For the run summary: the last evaluation and, with ``at_train_start``, the one before training."""
        out: dict[str, Any] = {"eval": dict(self.last_results)}
        if self.at_train_start:
            out["eval_at_start"] = dict(self.start_results)
        return out

    def evaluate(self, trainer, pl_module) -> dict[str, float]:
        """Reconstruct the subset, update, sync and log the metrics; returns the logged values."""
        self._last_step = trainer.global_step
        if not hasattr(pl_module, "reconstruct"):
            raise TypeError(
                f"reconstruction_metrics needs a system with reconstruct(batch, max_samples); "
                f"{type(pl_module).__name__} has none"
            )
        if self._subset is None:
            self._subset = self._gather_subset(trainer)
        if self._metrics is None:
            self._metrics = self._build_metrics()
        for metric in self._metrics.values():
            metric.reset()
        was_training = pl_module.training
        pl_module.eval()
        first_pair = None
        try:
            remaining = self.num_samples
            for batch in self._subset:
                if remaining <= 0:
                    break
                batch = _as_in_a_step(trainer, pl_module, batch)
                with torch.no_grad():
                    recs = pl_module.reconstruct(batch, remaining)
                remaining -= max(len(recs), 1)
                pairs = [((r["vertices"], r["faces"]), (r["gt_vertices"], r["gt_faces"]))
                         for r in recs if "faces" in r and "gt_vertices" in r and len(r["faces"]) > 0]
                if pairs:
                    preds, gts = [p for p, _ in pairs], [g for _, g in pairs]
                    for name in MESH_METRICS:
                        if name in self._metrics:
                            self._metrics[name].update(preds, gts)
                    if first_pair is None and "normal_maps" in self._metrics:
                        first_pair = self._metrics["normal_maps"].last_images
                if "material_maps" in self._metrics:
                    for r in recs:
                        if all(k in r for k in ("coords", "attrs", "gt_attrs", "gt_vertices", "gt_faces")):
                            self._update_materials(r, getattr(pl_module, "resolution", None))
        finally:
            pl_module.train(was_training)
        results: dict[str, float] = {}
        for name, metric in self._metrics.items():
            if int(metric.count) == 0 and not torch.distributed.is_initialized():
                continue  # nothing reconstructed (e.g. an empty decode): nothing to report
            try:
                values = metric.compute()  # a collective under DDP
            except RuntimeError as exc:
                log.warning("reconstruction_metrics: %s not computed: %s", name, exc)
                continue
            results.update({f"{self.prefix}{k}": float(v) for k, v in values.items()})
        if results:
            # Straight to the loggers: self.log would drop values on steps that are not multiples of the
            # trainer's log_every_n_steps. Also visible to checkpoint monitors through callback_metrics.
            trainer.callback_metrics.update({k: torch.tensor(v) for k, v in results.items()})
            if trainer.is_global_zero:
                for logger in trainer.loggers:
                    logger.log_metrics(results, step=trainer.global_step)
        if self.log_images and first_pair is not None and trainer.is_global_zero:
            self._log_grid(trainer, first_pair)
        self.last_results = results
        return results

    def _update_materials(self, rec: Mapping[str, Any], resolution: Optional[int]) -> None:
        if resolution is None:
            raise TypeError("reconstruction_metrics: material_maps needs the system's voxel `resolution`")
        size = self.metric_args.get("material_maps", {}).get("image_size", 512)
        gv, gf = rec["gt_vertices"], rec["gt_faces"]
        coords = rec["coords"].detach().cpu()
        pred = voxel_material_images(gv, gf, coords, rec["attrs"].detach().float().cpu(), resolution, image_size=size)
        gt = voxel_material_images(gv, gf, coords, rec["gt_attrs"].detach().float().cpu(), resolution, image_size=size)
        self._metrics["material_maps"].update(pred, gt)

    def _build_metrics(self) -> dict[str, Any]:
        out = {}
        for name in self.metric_names:
            kwargs = dict(self.metric_args.get(name, {}))
            kwargs.pop("image_size", None)  # used by the callback to render, not by the metric
            out[name] = METRICS.get(name)(**kwargs)
        return out

    def _log_grid(self, trainer, pair) -> None:
        pred, gt = pair  # (V, 3, H, W) each
        rows = [torch.cat(list(x.detach().float().cpu()), dim=2) for x in (pred, gt)]  # (3, H, V·W)
        grid = (torch.cat(rows, dim=1).clamp(0, 1).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        log_image(trainer, f"{self.prefix}normal_maps", grid)
        self.last_grid = grid
