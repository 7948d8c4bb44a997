"""The reference tables of the docs list what the code has: every registry with its built-in names and
modules (docs/architecture.md), every default callback and every registered callback (README.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml


ROOT = Path(__file__).resolve().parents[1]


def _row(text: str, first_cell: str) -> str:
    rows = [line for line in text.splitlines() if line.startswith(f"| {first_cell} |")]
    assert len(rows) == 1, f"expected one table row starting with {first_cell!r}, found {len(rows)}"
    return rows[0]


# The package's own registries and names, read in a fresh interpreter: tests of this process may create
# registries and register names of their own.
_LIST_REGISTRIES = """
import json
import trellis2.registry as registry
regs = {n: getattr(registry, n) for n in dir(registry) if isinstance(getattr(registry, n), registry.Registry)}
print(json.dumps({"count": len(registry.all_registries()),
                  "registries": {n: {"names": r.names(), "modules": list(r.builtin_modules)} for n, r in regs.items()}}))
"""


def _package_registries() -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    out = subprocess.run([sys.executable, "-c", _LIST_REGISTRIES], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_the_architecture_registry_table_lists_every_registry_its_names_and_modules():
    text = (ROOT / "docs" / "architecture.md").read_text()
    listed = _package_registries()
    # every registry the package creates is one of the names of trellis2.registry (no registry elsewhere)
    assert len(listed["registries"]) == listed["count"]
    for name, reg in listed["registries"].items():
        row = _row(text, f"`{name}`")
        missing = [f"`{n}`" for n in reg["names"] if f"`{n}`" not in row]
        missing += [f"`{m}`" for m in reg["modules"] if f"`{m}`" not in row]
        assert not missing, f"{name}: docs/architecture.md's row lacks {missing}"


def test_the_readme_callback_row_lists_the_default_and_the_registered_callbacks():
    row = _row((ROOT / "README.md").read_text(), "`callbacks/`")
    defaults = yaml.safe_load((ROOT / "conf" / "callbacks" / "default.yaml").read_text())
    registered = _package_registries()["registries"]["CALLBACKS"]["names"]
    used_by_default = {spec["name"] for spec in defaults.values() if isinstance(spec, dict) and "name" in spec}
    missing = [f"`{k}`" for k in defaults if f"`{k}`" not in row]
    missing += [f"`{n}`" for n in registered if n not in used_by_default and f"`{n}`" not in row]
    assert not missing, f"README.md's callbacks row lacks {missing}"
