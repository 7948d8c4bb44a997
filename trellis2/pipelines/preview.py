"""Preview sheet of a generated GLB: 4 views (the evaluation cameras' directions, each framed on the object's
bounds), shaded on top, normals below."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch
from PIL import Image

from trellis2.render import framed_eval_cameras, load_textured_mesh, render_textured

__all__ = ["render_preview"]


def render_preview(glb_path: Union[str, Path], out_path: Union[str, Path], resolution: int = 256,
                   background: float = 1.0, *, normalize: bool = False, z_up: Optional[bool] = None) -> Path:
    """Render the GLB (re-loaded into the Z-up world frame, not re-normalised) from the four evaluation
    directions, each view framed on the mesh's bounds (:func:`trellis2.render.framed_eval_cameras`: the
    whole object in every tile), and write a 2 × 4 PNG: shaded PBR views (row 1), world normals as
    ``(n + 1) / 2`` (row 2).

    ``normalize=True`` fits the mesh into the unit cube first (a textured input mesh keeps its own scale);
    ``z_up`` as in :func:`trellis2.render.load_textured_mesh` (None: glTF is Y-up)."""
    mesh = load_textured_mesh(glb_path, normalize=normalize, z_up=z_up)
    with torch.no_grad():
        maps = render_textured(mesh, framed_eval_cameras(mesh.vertices, int(resolution)), background=(background,) * 3)
    rgb = maps["rgba"][:, :3].clamp(0, 1)
    mask = maps.get("mask", torch.ones_like(rgb[:, :1]))
    normal = maps.get("normal", torch.zeros_like(rgb))
    normal = (normal * 0.5 + 0.5) * mask + background * (1 - mask)
    rows = [torch.cat(list(rgb), dim=2), torch.cat(list(normal.clamp(0, 1)), dim=2)]
    sheet = torch.cat(rows, dim=1).permute(1, 2, 0).cpu().numpy()
    out_path = Path(out_path)
    Image.fromarray(np.round(sheet * 255.0).astype(np.uint8), "RGB").save(out_path)
    return out_path
