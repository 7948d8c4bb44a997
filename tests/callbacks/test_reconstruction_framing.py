"""The reconstruction pictures frame each object whole (the metric cameras' 6° field cuts a unit box)."""

from __future__ import annotations

import torch
import trimesh

from trellis2.callbacks.reconstruction import Reconstruction
from trellis2.render import eval_cameras, render_mesh


def _unit_box():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))  # the normalised asset box, corners at ±0.5
    return torch.tensor(box.vertices, dtype=torch.float32), torch.tensor(box.faces)


def _touches_the_border(mask: torch.Tensor) -> bool:
    m = mask[:, 0] > 0
    return bool(m[:, 0, :].any() or m[:, -1, :].any() or m[:, :, 0].any() or m[:, :, -1].any())


def test_the_metric_cameras_cut_the_box_and_the_picture_cameras_hold_it():
    v, f = _unit_box()
    size = 64
    assert _touches_the_border(render_mesh(v, f, eval_cameras(resolution=size), size)["mask"])
    callback = Reconstruction(image_size=size)
    mask = render_mesh(v, f, callback._cameras(v), size)["mask"]
    assert not _touches_the_border(mask)
    assert mask.mean() > 0.15  # framed, not lost in the middle of the picture
    # the truth and the reconstruction share the cameras: a larger reconstruction widens both views
    assert not _touches_the_border(render_mesh(v * 1.3, f, callback._cameras(v, v * 1.3), size)["mask"])
