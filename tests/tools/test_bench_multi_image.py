"""``tools/bench_multi_image.py`` on a folder that is not a finished tiny-generator run: one line, exit 2 (the
figures themselves: tests/recipes/test_train_tiny.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_a_folder_without_a_finished_run_exits_2_naming_it(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "bench_multi_image.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert str(tmp_path) in proc.stderr and "summary.json" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr


def test_an_unknown_mode_exits_2_naming_the_known_ones(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "bench_multi_image.py"), str(tmp_path), "--modes",
                           "average"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 2 and "average" in proc.stderr and "multidiffusion" in proc.stderr, proc.stderr[-2000:]
