"""``tools/train_tiny_generator.py`` refuses a used output folder (e.g. after Ctrl-C) with one line, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_a_folder_holding_a_run_exits_2_with_the_reason_and_no_traceback(tmp_path):
    (tmp_path / "shards").mkdir()  # what an interrupted run leaves
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "train_tiny_generator.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "already holds a run" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
