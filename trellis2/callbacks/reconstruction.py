"""Validation reconstructions of the SC-VAE: a few held-out samples → meshes / GLBs / images.

After each validation run (rank 0 only) the callback takes the first validation batches holding
``num_samples`` samples, asks the system for inference reconstructions of them
(``system.reconstruct(batch, n)``: the shape VAE decodes with
its own predicted structure and flags; the material VAE decodes its materials on the input structure),
and writes, under ``<output dir>/<dirname>/step<global step>/``:

* ``<key>.glb`` — the reconstructed mesh (shape) or the ground-truth geometry coloured by the decoded
  base colour (material),
* ``<key>.png`` — normal maps (shape) or base colour (material) from the four evaluation cameras,
  reconstruction above ground truth,
* ``metrics.json`` — per sample: voxel/face counts and, for shapes, the voxel IoU of the decoded
  structure and, with a ground-truth mesh, the two-sided surface distance (mean and Hausdorff of exact
  point-to-mesh distances, in voxel units) of the reconstruction and of the input O-Voxel's own mesh
  (the round trip: the floor the representation sets at this resolution),
* ``overview.png`` — every sample's rows stacked, each labelled with its metrics (the run summary names
  the newest one as ``reconstruction_image``).

Views are framed on each sample's bounding sphere (the metric cameras' 6° field would cut the corners
of a unit-box object), the same cameras for the reconstruction and the truth.

Images also go to every logger that can take them (``log_image``: wandb; ``add_image``: tensorboard).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from trellis2.registry import CALLBACKS

from .image_log import caption, log_image
from trellis2.ovoxel.distance import hausdorff_distance
from trellis2.render import VoxelAttributes, eval_cameras, render_mesh
from trellis2.render.camera import EVAL_RADIUS

__all__ = ["Reconstruction"]

log = logging.getLogger(__name__)


@CALLBACKS.register("scvae_reconstruction")
class Reconstruction(Callback):
    """Write and log reconstructions of held-out samples after validation.

    Args:
        num_samples: samples of the first validation batch to reconstruct.
        dirname: folder under the trainer's ``default_root_dir``.
        image_size: side of each rendered view.
        every_n_validations: reconstruct on every n-th validation run.
        distance_points: surface points per mesh for the distance metric (0 disables it).
    """

    def __init__(self, num_samples: int = 2, dirname: str = "reconstructions", image_size: int = 256,
                 every_n_validations: int = 1, distance_points: int = 20000):
        if num_samples < 1 or every_n_validations < 1 or image_size < 8:
            raise ValueError("scvae_reconstruction: num_samples and every_n_validations must be >= 1, image_size >= 8")
        self.num_samples = int(num_samples)
        self.dirname = dirname
        self.image_size = int(image_size)
        self.every_n_validations = int(every_n_validations)
        self.distance_points = int(distance_points)
        self._batches: list[tuple[dict, int]] = []  # (validation batch, samples to take from it)
        self._validations = 0
        self.last_metrics: list[dict[str, Any]] = []
        self.last_dir: Optional[Path] = None
        self.last_image: Optional[Path] = None

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
        wanted = self.num_samples - sum(n for _, n in self._batches)
        if wanted > 0 and isinstance(batch, dict) and not batch.get("is_padding"):
            self._batches.append((batch, min(wanted, _batch_size(batch))))

    def on_validation_epoch_end(self, trainer, pl_module):
        batches, self._batches = self._batches, []
        if trainer.sanity_checking or not batches:
            return
        self._validations += 1
        if (self._validations - 1) % self.every_n_validations or not trainer.is_global_zero:
            return
        if not hasattr(pl_module, "reconstruct"):
            raise TypeError(f"scvae_reconstruction needs a system with reconstruct(batch, n); {type(pl_module).__name__} has none")
        was_training = pl_module.training
        pl_module.eval()
        try:
            recs = [rec for batch, n in batches for rec in pl_module.reconstruct(batch, n)]
        finally:
            pl_module.train(was_training)
        out_dir = Path(trainer.default_root_dir) / self.dirname / f"step{trainer.global_step:08d}"
        out_dir.mkdir(parents=True, exist_ok=True)
        metrics, images = [], []
        for i, rec in enumerate(recs):
            name = _safe_name(rec.get("key", f"sample{i}"))
            if "faces" in rec:
                m, image = self._shape(rec, out_dir / f"{name}.glb", getattr(pl_module, "resolution", 1), name)
            else:
                m, image = self._material(rec, out_dir / f"{name}.glb", getattr(pl_module, "resolution", 1), name)
            m["key"] = rec.get("key", name)
            metrics.append(m)
            if image is not None:
                _save_png(image, out_dir / f"{name}.png")
                log_image(trainer, f"reconstruction/{i}", image)
                images.append(image)
        (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
        self.last_metrics, self.last_dir = metrics, out_dir
        if images:
            width = max(img.shape[1] for img in images)
            self.last_image = out_dir / "overview.png"
            _save_png(np.concatenate([np.pad(img, ((0, 0), (0, width - img.shape[1]), (0, 0))) for img in images]),
                      self.last_image)
        for key, metric in (("recon_distance_voxels", "distance_mean_voxels"),
                            ("roundtrip_distance_voxels", "roundtrip_distance_mean_voxels")):
            values = [m[metric] for m in metrics if np.isfinite(m.get(metric, np.nan))]
            if values:
                pl_module.log(f"val/{key}", float(np.mean(values)), rank_zero_only=True)

    def summary(self) -> dict[str, Any]:
        """For the run summary: the newest overview picture (``None`` before the first validation)."""
        return {"reconstruction_image": str(self.last_image) if self.last_image is not None else None}

    # --- per kind --------------------------------------------------------------------------------
    def _shape(self, rec, path: Path, resolution: int, label: str):
        import trimesh

        v, f = rec["vertices"].detach().float().cpu(), rec["faces"].detach().cpu()
        trimesh.Trimesh(v.numpy(), f.numpy(), process=False).export(path)
        m: dict[str, Any] = {"voxels": int(rec["ovoxel"].coords.shape[0]), "faces": int(f.shape[0])}
        if "structure_iou" in rec:
            m["structure_iou"] = float(rec["structure_iou"])
        if "gt_vertices" not in rec:
            cams = self._cameras(v)
            return m, caption(self._normal_views(v, f, cams), f"{label}: ours, {_describe(m)}")
        gv, gf = rec["gt_vertices"].float().cpu(), rec["gt_faces"].cpu()
        if self.distance_points:
            m.update(self._distance(v, f, gv, gf, resolution, "distance"))
            if "roundtrip_vertices" in rec:
                rv, rf = rec["roundtrip_vertices"].float().cpu(), rec["roundtrip_faces"].cpu()
                m.update(self._distance(rv, rf, gv, gf, resolution, "roundtrip_distance"))
        cams = self._cameras(v, gv)
        views = [caption(self._normal_views(v, f, cams), f"{label}: ours, {_describe(m)}"),
                 caption(self._normal_views(gv, gf, cams), f"{label}: truth")]
        return m, np.concatenate(views, 0)

    def _distance(self, v, f, gv, gf, resolution: int, prefix: str) -> dict[str, float]:
        if not f.numel():
            return {f"{prefix}_mean_voxels": float("inf")}
        d = hausdorff_distance(v.numpy(), f.numpy(), gv.numpy(), gf.numpy(), samples=self.distance_points)
        return {f"{prefix}_mean_voxels": d.mean * resolution, f"{prefix}_max_voxels": d.hausdorff * resolution}

    def _material(self, rec, path: Path, resolution: int, label: str):
        import trimesh

        m: dict[str, Any] = {"voxels": int(rec["coords"].shape[0])}
        if "gt_vertices" not in rec:
            return m, None
        gv, gf = rec["gt_vertices"].float().cpu(), rec["gt_faces"].cpu()
        field = VoxelAttributes(rec["coords"].cpu(), rec["attrs"].float().cpu(), resolution)
        colors = field.sample(gv)[:, :3].clamp(0, 1)
        rgba = np.concatenate([(colors.numpy() * 255).astype(np.uint8), np.full((len(gv), 1), 255, np.uint8)], 1)
        trimesh.Trimesh(gv.numpy(), gf.numpy(), vertex_colors=rgba, process=False).export(path)
        # the decoded material painted on the ground-truth surface
        return m, caption(self._attr_views(gv, gf, field, self._cameras(gv)), f"{label}: ours (on the true surface)")

    # --- images ----------------------------------------------------------------------------------
    def _cameras(self, *vertex_sets: torch.Tensor):
        """The evaluation views with the field of view widened to hold every vertex of ``vertex_sets``."""
        reach = max([float(v.norm(dim=-1).max()) for v in vertex_sets if v.numel()] or [0.5])
        # half-angle of the bounding sphere about the origin, seen from EVAL_RADIUS, with a 10 % margin
        half = math.asin(min(0.99, 1.1 * reach / EVAL_RADIUS))
        return eval_cameras(resolution=self.image_size, radius=EVAL_RADIUS, fov_deg=math.degrees(2 * half))

    def _normal_views(self, v: torch.Tensor, f: torch.Tensor, cams) -> np.ndarray:
        if f.numel() == 0:
            return np.zeros((self.image_size, self.image_size * len(cams), 3), np.uint8)
        maps = render_mesh(v, f, cams, self.image_size)
        img = (maps["normal"] * 0.5 + 0.5) * maps["mask"]
        return _tile(img)

    def _attr_views(self, v: torch.Tensor, f: torch.Tensor, field, cams) -> np.ndarray:
        maps = render_mesh(v, f, cams, self.image_size, {"attrs": field})
        return _tile(maps["attrs"][:, :3].clamp(0, 1))



def _describe(m: dict[str, Any]) -> str:
    """The caption's metrics: structure IoU, mean distance (and the round trip's) in voxels, faces."""
    parts = []
    if "structure_iou" in m:
        parts.append(f"IoU {m['structure_iou']:.3f}")
    if "distance_mean_voxels" in m:
        text = f"dist {m['distance_mean_voxels']:.3g} vox"
        if "roundtrip_distance_mean_voxels" in m:
            text += f" (round trip {m['roundtrip_distance_mean_voxels']:.2g})"
        parts.append(text)
    parts.append(f"{m['faces']} faces")
    return ", ".join(parts)


def _tile(maps: torch.Tensor) -> np.ndarray:
    """(B, 3, H, W) in [0, 1] → (H, B·W, 3) uint8."""
    img = maps.detach().float().clamp(0, 1).cpu().permute(0, 2, 3, 1)
    img = torch.cat(list(img), dim=1)
    return (img.numpy() * 255 + 0.5).astype(np.uint8)


def _save_png(image: np.ndarray, path: Path) -> None:
    from PIL import Image

    Image.fromarray(image).save(path)


def _batch_size(batch: dict) -> int:
    keys = batch.get("keys")
    return len(keys) if keys is not None else 1


def _safe_name(key: Any) -> str:
    s = "".join(c if c.isalnum() or c in "-_" else "_" for c in str(key))
    return s[:80] or "sample"
