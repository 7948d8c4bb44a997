"""Fixtures of the pipeline tests: one tiny random pipeline (official layout) per session, built and run
with one torch thread (the sparse convolutions' scatter steps are much faster single-threaded on a busy
CPU, see tests/conftest.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from trellis2.pipelines.tiny import make_tiny_pipeline

FAST_STEPS = 2  # sampling steps of the tiny test pipeline (the other sampler parameters are official)


@pytest.fixture(scope="session")
def tiny_pipeline_dir(tmp_path_factory):
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return make_tiny_pipeline(tmp_path_factory.mktemp("tiny_pipeline"), seed=0, steps=FAST_STEPS)
    finally:
        torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def tiny_pipeline(tiny_pipeline_dir):
    from trellis2.pipelines import ImageTo3DPipeline

    return ImageTo3DPipeline.from_pretrained(tiny_pipeline_dir)


def synthetic_rgba(size: int = 96, seed: int = 0) -> Image.Image:
    """A generated RGBA image: a coloured disc with a soft edge on a transparent background."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size]
    r = np.hypot(xx - size * 0.55, yy - size * 0.45)
    alpha = np.clip((size * 0.3 - r) / 3.0, 0, 1)
    rgb = np.stack([xx / size, yy / size, 0.5 + 0.5 * np.sin(xx / 7.0)], -1) * 255
    rgb = rgb + rng.normal(0, 8, rgb.shape)
    arr = np.concatenate([np.clip(rgb, 0, 255), alpha[..., None] * 255], -1).astype(np.uint8)
    return Image.fromarray(arr, "RGBA")


@pytest.fixture
def generated_image():
    return synthetic_rgba()


@pytest.fixture
def make_image():
    """``make_image(size=96, seed=0)`` → a generated RGBA image (for tests that need several)."""
    return synthetic_rgba


HF_REPO = "microsoft/TRELLIS.2-4B"
HF_COMMIT = "0123456789abcdef0123456789abcdef01234567"


def write_hf_cache(cache: Path, pipeline_dir: Path, repo: str = HF_REPO, commit: str = HF_COMMIT) -> Path:
    """A Hugging Face cache (huggingface_hub's layout) holding ``pipeline_dir`` as the ``main`` snapshot of
    ``repo``; returns the snapshot folder."""
    root = cache / ("models--" + repo.replace("/", "--"))
    snapshot = root / "snapshots" / commit
    shutil.copytree(pipeline_dir, snapshot)
    (root / "refs").mkdir(parents=True)
    (root / "refs" / "main").write_text(commit)
    return snapshot


@pytest.fixture
def make_hf_cache():
    """``make_hf_cache(cache, pipeline_dir, repo=HF_REPO, commit=HF_COMMIT)`` → the snapshot folder."""
    return write_hf_cache
