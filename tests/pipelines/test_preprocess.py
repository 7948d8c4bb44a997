"""Reading input images: unreadable files fail naming the file, tiny images are warned about."""

from __future__ import annotations

import logging

import pytest
from PIL import Image

from trellis2.pipelines.preprocess import MIN_IMAGE_SIDE, ImageReadError, read_image


def test_a_tiny_image_is_read_with_a_warning_naming_it(tmp_path, caplog):
    Image.new("RGB", (1, 1), (200, 10, 10)).save(tmp_path / "dot.png")
    Image.new("RGB", (MIN_IMAGE_SIDE, 2 * MIN_IMAGE_SIDE)).save(tmp_path / "fine.png")
    with caplog.at_level(logging.WARNING, logger="trellis2.pipelines.preprocess"):
        assert read_image(tmp_path / "dot.png").size == (1, 1)
        read_image(tmp_path / "fine.png")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1, warnings  # the 64 × 128 image is not warned about
    assert "dot.png" in warnings[0] and "1×1 px" in warnings[0] and "tiny" in warnings[0]


def test_an_unreadable_image_names_the_file_once(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.raises(ImageReadError) as err:
        read_image(tmp_path / "broken.png")
    assert str(err.value).count(str(tmp_path / "broken.png")) == 1
