"""``tools/mesh_report.py``: one table row per readable mesh, the unreadable ones named on stderr (exit 2)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import trimesh

REPO = Path(__file__).resolve().parents[2]


def test_reports_each_mesh_and_names_the_unreadable_one(tmp_path):
    box, holed = tmp_path / "box.ply", tmp_path / "holed.obj"
    mesh = trimesh.creation.box()
    mesh.export(box)
    trimesh.Trimesh(mesh.vertices, mesh.faces[1:], process=False).export(holed)
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"glTF not really")
    out = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "mesh_report.py"), str(box), str(broken), str(holed),
                           "--json", str(out)], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "broken.glb" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| box") or line.startswith("| holed")]
    assert len(rows) == 2, proc.stdout
    reports = {Path(r["file"]).name: r for r in json.loads(out.read_text())}
    assert reports["box.ply"]["watertight"] and reports["box.ply"]["holes"] == 0
    assert not reports["holed.obj"]["watertight"] and reports["holed.obj"]["holes"] == 1
