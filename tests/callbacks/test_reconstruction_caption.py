"""Reconstruction images carry their labels (asset, ours / truth)."""

from __future__ import annotations

import numpy as np

from trellis2.callbacks.image_log import CAPTION_HEIGHT, caption


def test_caption_adds_a_text_strip_above_the_image():
    image = np.full((32, 96, 3), 128, np.uint8)
    out = caption(image, "asset_7: ours")
    assert out.shape == (32 + CAPTION_HEIGHT, 96, 3)
    assert np.array_equal(out[CAPTION_HEIGHT:], image)
    strip = out[:CAPTION_HEIGHT]
    assert strip.max() > 200 and (strip == 0).mean() > 0.5  # light text on black
    assert not np.array_equal(caption(image, "asset_7: truth")[:CAPTION_HEIGHT], strip)
