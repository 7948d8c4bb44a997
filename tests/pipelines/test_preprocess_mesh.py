"""Preprocessing (alpha kept or background removed, crop around alpha > 0.8, premultiply) and hole filling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from trellis2.pipelines import ImageReadError, preprocess_image, read_image
from trellis2.pipelines.background import BackgroundRemover, NoBackgroundRemoval
from trellis2.ovoxel.postprocess import boundary_loops, fill_holes
from trellis2.registry import BACKGROUND_REMOVERS


class _Forbidden(BackgroundRemover):
    def __call__(self, image):
        raise AssertionError("an image with a real alpha must not go through background removal")


class _Rect(BackgroundRemover):
    """Marks the rectangle x ∈ [10, 30), y ∈ [20, 60) as the object."""

    def __call__(self, image):
        a = np.zeros((image.height, image.width), np.uint8)
        a[20:60, 10:30] = 255
        out = image.convert("RGBA")
        out.putalpha(Image.fromarray(a))
        return out


def test_real_alpha_is_kept_cropped_square_and_premultiplied():
    arr = np.zeros((100, 120, 4), np.uint8)
    arr[..., :3] = 200
    arr[30:50, 40:80, 3] = 255   # object, 40 wide × 20 high
    arr[10:20, 0:10, 3] = 150    # faint halo (alpha < 0.8): not in the box
    out = preprocess_image(Image.fromarray(arr, "RGBA"), _Forbidden())
    assert out.mode == "RGB" and out.width == out.height == 39  # max(w, h) between extreme pixel indices
    px = np.asarray(out)
    assert px[19, 19].tolist() == [200, 200, 200]  # inside the object: unchanged colour (alpha 1)
    assert px[0, 0].tolist() == [0, 0, 0]          # outside: premultiplied by alpha 0 → black


def test_image_without_alpha_goes_through_the_remover():
    img = Image.new("RGB", (80, 80), (255, 0, 0))
    out = preprocess_image(img, _Rect())
    assert out.size == (39, 39)
    assert np.asarray(NoBackgroundRemoval()(img))[..., 3].min() == 255
    assert sorted(BACKGROUND_REMOVERS.names()) == ["birefnet", "none", "rembg"]
    with pytest.raises(ImageReadError, match="no foreground"):
        preprocess_image(Image.new("RGBA", (8, 8), (0, 0, 0, 0)), _Forbidden())


def test_unreadable_image_names_the_file(tmp_path):
    bad = tmp_path / "x.png"
    bad.write_bytes(b"nope")
    with pytest.raises(ImageReadError, match="x.png"):
        read_image(bad)
    with pytest.raises(ImageReadError, match="not found"):
        read_image(tmp_path / "missing.png")


def _cube():
    v = torch.tensor([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=torch.float32) * 0.01
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = torch.tensor([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return v, f


def test_fill_holes_closes_small_holes_only():
    v, f = _cube()
    assert boundary_loops(f.numpy()) == []
    open_f = f[2:]  # one side of the cube removed: a square hole of perimeter 0.04
    assert len(boundary_loops(open_f.numpy())) == 1
    v2, f2, n = fill_holes(v, open_f, max_perimeter=0.05)
    assert n == 1 and v2.shape[0] == 9 and f2.shape[0] == open_f.shape[0] + 4
    assert boundary_loops(f2.numpy()) == []
    # orientation kept: every edge of the closed mesh is used once in each direction
    e = np.concatenate([f2.numpy()[:, [0, 1]], f2.numpy()[:, [1, 2]], f2.numpy()[:, [2, 0]]])
    assert len({tuple(x) for x in e.tolist()}) == len(e)
    _, _, n = fill_holes(v, open_f, max_perimeter=0.03)
    assert n == 0  # the hole is larger than the limit


def test_rembg_without_the_package_or_model_is_a_clear_error(tmp_path, monkeypatch):
    import importlib.util

    from trellis2.pipelines import ModelFileNotFoundError, RembgRemover

    if importlib.util.find_spec("rembg") is None:
        with pytest.raises(ImportError, match="pip install rembg"):
            RembgRemover()
    else:
        monkeypatch.setenv("U2NET_HOME", str(tmp_path))
        with pytest.raises(ModelFileNotFoundError, match=str(tmp_path / "u2net.onnx")):
            RembgRemover("u2net")
