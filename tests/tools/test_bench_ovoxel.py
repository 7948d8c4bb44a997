"""The side-by-side baseline of ``tools/bench_ovoxel.py``: a git revision's converter imported on its own."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_ovoxel", ROOT / "tools" / "bench_ovoxel.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _has_git_history() -> bool:
    if shutil.which("git") is None:
        return False
    r = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", "HEAD:trellis2/ovoxel/convert.py"],
                       capture_output=True)
    return r.returncode == 0


@pytest.mark.skipif(not _has_git_history(), reason="needs a git checkout with history")
def test_baseline_revision_is_imported_as_its_own_package(tmp_path):
    bench = _bench()
    path_before = list(sys.path)
    mod, sha = bench.import_baseline("HEAD", ROOT, tmp_path)
    assert sys.path == path_before  # imported from its folder, without adding it to the search path
    assert mod.__name__ == f"ovoxel_baseline_{sha}"
    assert callable(mod.mesh_to_ovoxel)  # loads its submodules (the package imports them on first use)
    # its modules come from the extracted revision, not from the working tree's package
    assert Path(mod.__file__).resolve().parent == (tmp_path / mod.__name__).resolve()
    assert Path(sys.modules[f"{mod.__name__}.convert"].__file__).resolve().parent == Path(mod.__file__).resolve().parent


def test_unknown_revision_is_a_clear_error(tmp_path):
    bench = _bench()
    with pytest.raises(SystemExit, match="--baseline no-such-revision-xyz"):
        bench.import_baseline("no-such-revision-xyz", ROOT, tmp_path)

