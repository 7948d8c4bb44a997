"""Fixtures of the demo tests: a tiny random pipeline folder and a generated RGBA image."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from PIL import Image

from demo_harness import FAST_STEPS, disc_rgba
from trellis2.pipelines.tiny import make_tiny_pipeline


@pytest.fixture(scope="session")
def demo_pipeline_dir(tmp_path_factory) -> Path:
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return make_tiny_pipeline(tmp_path_factory.mktemp("demo_pipeline"), seed=0, steps=FAST_STEPS)
    finally:
        torch.set_num_threads(previous)


@pytest.fixture
def generated_rgba() -> Image.Image:
    return disc_rgba()
