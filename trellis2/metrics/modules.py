"""The metrics as ``torchmetrics.Metric`` objects: they accumulate per-asset values over ``update`` calls
and sum their states across ranks (``dist_reduce_fx="sum"``) before ``compute``, which returns a
dict of means over all assets seen on all ranks.

Registered in :data:`trellis2.registry.METRICS` under the names in each class's ``name``.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor

from ..registry import METRICS
from .clip import ClipImageEncoder, clip_score
from .geometry import (
    CD_F1_THRESHOLD,
    MD_F1_THRESHOLD,
    REPORT_SCALE,
    DistanceF1,
    mesh_distance,
    outer_chamfer_distance,
)
from .image import PSNR_CAP_DB, psnr
from .base import AssetMeanMetric, mesh_list
from .clip import load_clip
from .mesh_input import as_triangle_mesh
from .render_metrics import load_lpips_distance

__all__ = [
    "AssetMeanMetric",
    "MeshDistanceMetric",
    "OuterChamferMetric",
    "ImagePSNRMetric",
    "ImageLPIPSMetric",
    "ClipScoreMetric",
]


class _DistanceMetric(AssetMeanMetric):
    keys = ("distance", "f1", "precision", "recall")
    distance_name = "distance"

    def _fn(self, pred, gt) -> DistanceF1:  # pragma: no cover - abstract
        raise NotImplementedError

    def update(self, preds, targets) -> None:  # type: ignore[override]
        """``preds``/``targets``: one mesh or a sequence of meshes (``(vertices, faces)`` or trimesh)."""
        preds, targets = mesh_list(preds), mesh_list(targets)
        if len(preds) != len(targets):
            raise ValueError(f"{type(self).__name__}: {len(preds)} predictions but {len(targets)} targets")
        for pred, gt in zip(preds, targets):
            r = self._fn(pred, gt)
            self._add({"distance": r.distance * REPORT_SCALE, "f1": r.f1, "precision": r.precision, "recall": r.recall})

    def output_name(self, key: str) -> str:
        return self.distance_name if key == "distance" else f"{self.distance_name}_{key}"


@METRICS.register("mesh_distance")
class MeshDistanceMetric(_DistanceMetric):
    """MD ×1e6 and F1 @ 1e-8 (full surfaces, point-to-mesh). ``compute`` → ``md``, ``md_f1``,
    ``md_precision``, ``md_recall``."""

    higher_is_better = False
    distance_name = "md"

    def __init__(self, n_points: int = 1_000_000, threshold: float = MD_F1_THRESHOLD, seed: int = 0,
                 backend: str = "open3d", **kwargs: Any):
        super().__init__(**kwargs)
        self.n_points, self.threshold, self.seed, self.backend = n_points, threshold, seed, backend

    def _fn(self, pred, gt) -> DistanceF1:
        p, g = as_triangle_mesh(pred, name="pred"), as_triangle_mesh(gt, name="gt")
        return mesh_distance(p.vertices, p.faces, g.vertices, g.faces, n_points=self.n_points,
                             threshold=self.threshold, seed=self.seed, backend=self.backend)



@METRICS.register("outer_chamfer")
class OuterChamferMetric(_DistanceMetric):
    """CD ×1e6 and F1 @ 1e-6 on outer surfaces (100 depth views). ``compute`` → ``cd``, ``cd_f1``,
    ``cd_precision``, ``cd_recall``."""

    higher_is_better = False
    distance_name = "cd"

    def __init__(self, n_points: int = 1_000_000, n_views: int = 100, resolution: int = 256,
                 threshold: float = CD_F1_THRESHOLD, seed: int = 0, nn_backend: str = "open3d",
                 **kwargs: Any):
        super().__init__(**kwargs)
        self.n_points, self.n_views, self.resolution = n_points, n_views, resolution
        self.threshold, self.seed, self.nn_backend = threshold, seed, nn_backend

    def _fn(self, pred, gt) -> DistanceF1:
        p, g = as_triangle_mesh(pred, name="pred"), as_triangle_mesh(gt, name="gt")
        return outer_chamfer_distance(p.vertices, p.faces, g.vertices, g.faces, n_points=self.n_points,
                                      n_views=self.n_views, resolution=self.resolution,
                                      threshold=self.threshold, seed=self.seed, nn_backend=self.nn_backend)



def _per_asset(values: Tensor, n_assets: int) -> Tensor:
    """(N·V,) or (N, V) per-view values → (N,) per-asset means over views."""
    return values.reshape(n_assets, -1).mean(-1)


def _views(x: Tensor) -> tuple[Tensor, int]:
    """(N, V, C, H, W) → ((N·V, C, H, W), N); (N, C, H, W) is N assets of one view each."""
    if x.ndim == 5:
        return x.flatten(0, 1), x.shape[0]
    if x.ndim == 4:
        return x, x.shape[0]
    raise ValueError(f"expected images (N, C, H, W) or (N, V, C, H, W), got shape {tuple(x.shape)}")


@METRICS.register("psnr")
class ImagePSNRMetric(AssetMeanMetric):
    """PSNR (dB, capped at 100, see :mod:`trellis2.metrics.image`) per view, averaged per asset then over
    assets. ``update(preds, targets)`` with ``(N, V, C, H, W)`` or ``(N, C, H, W)`` in [0, data_range]."""

    keys = ("psnr",)
    higher_is_better = True

    def __init__(self, data_range: float = 1.0, cap_db: float = PSNR_CAP_DB, **kwargs: Any):
        super().__init__(**kwargs)
        self.data_range, self.cap_db = data_range, cap_db

    def update(self, preds: Tensor, targets: Tensor) -> None:  # type: ignore[override]
        p, n = _views(preds)
        t, _ = _views(targets)
        per_view = psnr(p, t, data_range=self.data_range, cap_db=self.cap_db)
        self._add({"psnr": _per_asset(per_view, n)})


@METRICS.register("lpips")
class ImageLPIPSMetric(AssetMeanMetric):
    """LPIPS per view (images in [0, 1]), averaged per asset then over assets.

    ``lpips_fn`` maps two ``(B, 3, H, W)`` batches in [0, 1] to ``(B,)`` distances; by default the
    project's loader :func:`trellis2.metrics.render_metrics.load_lpips_distance` (VGG, pretrained weights).
    """

    keys = ("lpips",)
    higher_is_better = False

    def __init__(self, lpips_fn: Callable[[Tensor, Tensor], Tensor] | None = None, batch_size: int = 8,
                 **kwargs: Any):
        super().__init__(**kwargs)
        if lpips_fn is None:
            lpips_fn = load_lpips_distance()
        self.lpips_fn = lpips_fn
        self.batch_size = batch_size

    @torch.no_grad()
    def update(self, preds: Tensor, targets: Tensor) -> None:  # type: ignore[override]
        p, n = _views(preds)
        t, _ = _views(targets)
        if p.shape != t.shape:
            raise ValueError(f"lpips: shapes differ, {tuple(p.shape)} vs {tuple(t.shape)}")
        vals = torch.cat([self.lpips_fn(p[s : s + self.batch_size], t[s : s + self.batch_size]).reshape(-1)
                          for s in range(0, p.shape[0], self.batch_size)])
        self._add({"lpips": _per_asset(vals.double().cpu(), n)})


@METRICS.register("clip_score")
class ClipScoreMetric(AssetMeanMetric):
    """CLIP score: cosine similarity of the prompt image's CLIP embedding with each of the asset's renders
    (shaded renders for CLIP, normal maps for CLIP-N), mean over views then over assets.

    ``encoder``: a :class:`~trellis2.metrics.clip.ClipImageEncoder` or a name/path for
    :func:`~trellis2.metrics.clip.load_clip`.
    """

    keys = ("clip_score",)
    higher_is_better = True

    def __init__(self, encoder: ClipImageEncoder | str, **kwargs: Any):
        super().__init__(**kwargs)
        if not isinstance(encoder, ClipImageEncoder):
            encoder = load_clip(encoder)
        self.encoder = encoder

    def update(self, prompt_images: Tensor, renders: Tensor) -> None:  # type: ignore[override]
        self._add({"clip_score": clip_score(self.encoder, prompt_images, renders).double().cpu()})
