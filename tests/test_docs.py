"""The reference tables of the docs list what the code has: every registry with its built-in names and
modules (docs/architecture.md), every default callback and every registered callback (README.md)."""

from __future__ import annotations

from pathlib import Path

import yaml

import trellis2.registry as registry

ROOT = Path(__file__).resolve().parents[1]


def _row(text: str, first_cell: str) -> str:
    rows = [line for line in text.splitlines() if line.startswith(f"| {first_cell} |")]
    assert len(rows) == 1, f"expected one table row starting with {first_cell!r}, found {len(rows)}"
    return rows[0]


def _defined_in_a_test(obj) -> bool:
    module = getattr(obj, "__module__", None) or ""
    return any(part.startswith(("test_", "conftest")) or part == "tests" for part in module.split("."))


def test_the_architecture_registry_table_lists_every_registry_its_names_and_modules():
    text = (ROOT / "docs" / "architecture.md").read_text()
    names = [n for n in dir(registry) if isinstance(getattr(registry, n), registry.Registry)]
    assert len(names) == len(registry.all_registries())
    for name in names:
        reg = getattr(registry, name)
        row = _row(text, f"`{name}`")
        # names the package itself registers (a test may add its own to a registry of the same process)
        builtin = [n for n in reg.names() if not _defined_in_a_test(reg.get(n))]
        missing = [f"`{n}`" for n in builtin if f"`{n}`" not in row]
        missing += [f"`{m}`" for m in reg.builtin_modules if f"`{m}`" not in row]
        assert not missing, f"{name}: docs/architecture.md's row lacks {missing}"


def test_the_readme_callback_row_lists_the_default_and_the_registered_callbacks():
    row = _row((ROOT / "README.md").read_text(), "`callbacks/`")
    defaults = yaml.safe_load((ROOT / "conf" / "callbacks" / "default.yaml").read_text())
    registered = registry.CALLBACKS.names()
    used_by_default = {spec["name"] for spec in defaults.values() if isinstance(spec, dict) and "name" in spec}
    missing = [f"`{k}`" for k in defaults if f"`{k}`" not in row]
    missing += [f"`{n}`" for n in registered if n not in used_by_default and f"`{n}`" not in row]
    assert not missing, f"README.md's callbacks row lacks {missing}"
