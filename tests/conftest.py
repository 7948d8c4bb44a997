"""Shared fixtures. ``shared_dir`` points at ``../shared`` (assets and design notes) and skips cleanly
when it is absent, so the suite runs on a bare clone too."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("TRELLIS2_SHARED_DIR", REPO_ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED_DIR.is_dir():
        pytest.skip(f"shared assets not found at {SHARED_DIR}")
    return SHARED_DIR


@pytest.fixture(scope="session")
def shared_meshes(shared_dir: Path) -> Path:
    d = shared_dir / "assets" / "meshes"
    if not d.is_dir():
        pytest.skip(f"shared meshes not found at {d}")
    return d


@pytest.fixture(scope="session")
def design_dir(shared_dir: Path) -> Path:
    d = shared_dir / "design"
    if not d.is_dir():
        pytest.skip(f"design notes not found at {d}")
    return d


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture
def one_torch_thread():
    """One intra-op thread for the test, restored afterwards: on a busy 2-core machine the sparse conv's
    gather/scatter steps run several times faster single-threaded (docs/benchmarks.md, SC-VAE)."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session", autouse=True)
def _data_dir_outside_the_checkout(tmp_path_factory):
    """Experiments generate their synthetic datasets under ``paths.data_dir`` (default ``data/`` of the
    working directory); the suite keeps them in one session folder (shared by all tests, subprocesses
    included, so each dataset is built once) instead of writing into the checkout."""
    if "TRELLIS2_DATA_DIR" in os.environ:
        yield
        return
    os.environ["TRELLIS2_DATA_DIR"] = str(tmp_path_factory.mktemp("data"))
    try:
        yield
    finally:
        os.environ.pop("TRELLIS2_DATA_DIR", None)


def pytest_collection_modifyitems(config, items):
    """Test files that raise their time limit (``@pytest.mark.timeout``: the long overfit runs) first, the
    largest limit first, each file's tests in their own order. Under ``-n 2 --dist loadfile`` the long files
    then start at once on both workers and the short ones fill in around them, instead of one long file
    running alone at the end (measured: suite 23:09 with collection order)."""

    def limit(item) -> float:
        marker = item.get_closest_marker("timeout")
        if marker is None:
            return 0.0
        return float(marker.kwargs.get("timeout", marker.args[0] if marker.args else 0.0))

    file_limit: dict = {}
    first_seen: dict = {}
    for i, item in enumerate(items):
        file_limit[item.path] = max(file_limit.get(item.path, 0.0), limit(item))
        first_seen.setdefault(item.path, i)
    items.sort(key=lambda item: (-file_limit[item.path], first_seen[item.path]))
