"""``tools/bench_flow.py`` runs end to end on a tiny case and its elastic rows trade memory for k."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_bench_flow_prints_the_matmul_rates_and_memory_falls_with_elastic_k():
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "bench_flow.py"), "--models", "shape_flow", "--tokens", "96",
         "--changes", "baseline", "--elastic-k", "1", "2"],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "torch.mm fp32" in proc.stdout and "bf16" in proc.stdout
    rows = [line.split("|") for line in proc.stdout.splitlines() if line.startswith("| shape_flow")]
    assert [r[5].strip() for r in rows] == ["baseline (fp32, sdpa)", "first 1 blocks checkpointed",
                                            "first 2 blocks checkpointed"]
    saved = [float(r[12]) for r in rows]
    assert saved[0] > saved[1] > saved[2], saved


def test_bench_flow_times_the_single_step_with_repeats_zero():
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "bench_flow.py"), "--models", "shape_flow", "--tokens", "64",
         "--changes", "baseline", "--repeats", "0"],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = [line.split("|") for line in proc.stdout.splitlines() if line.startswith("| shape_flow")]
    assert len(rows) == 1
    wall_ms, cpu_ms = float(rows[0][6]), float(rows[0][8])
    assert 0 < wall_ms < 600_000 and 0 < cpu_ms < 600_000, rows  # a measured step, not inf
    bad = subprocess.run([sys.executable, str(REPO / "tools" / "bench_flow.py"), "--repeats", "-1"],
                         capture_output=True, text=True, timeout=600, cwd=REPO)
    assert bad.returncode == 2 and "--repeats must be >= 0" in bad.stderr
