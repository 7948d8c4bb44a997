from __future__ import annotations

import sys
import types
from importlib import metadata

import pytest

from trellis2 import registry as reg


def test_register_and_get_roundtrip():
    r = reg.Registry("test_kind_roundtrip")

    @r.register("alpha")
    class Alpha:
        pass

    assert r.get("alpha") is Alpha
    assert "alpha" in r
    assert r.names() == ["alpha"]


def test_unknown_name_lists_known_names():
    r = reg.Registry("test_kind_unknown")
    r.add("one", 1)
    r.add("two", 2)
    with pytest.raises(reg.UnknownPluginError) as err:
        r.get("three")
    msg = str(err.value)
    assert "'three'" in msg and "one" in msg and "two" in msg and "test_kind_unknown" in msg


def test_duplicate_registration_is_refused_unless_overridden():
    r = reg.Registry("test_kind_dup")
    r.add("x", 1)
    with pytest.raises(ValueError, match="already registered"):
        r.add("x", 2)
    r.add("x", 2, override=True)
    assert r.get("x") == 2


def test_duplicate_registry_kind_is_refused():
    reg.Registry("test_kind_unique")
    with pytest.raises(ValueError):
        reg.Registry("test_kind_unique")


def test_entry_point_plugin_is_discovered(monkeypatch):
    """A third-party module advertised in the `trellis2.plugins` group registers itself on lookup."""
    target = reg.Registry("test_kind_entry_point")
    module = types.ModuleType("fake_trellis2_plugin")

    def setup():
        target.add("from_plugin", "hello")

    module.setup = setup
    monkeypatch.setitem(sys.modules, "fake_trellis2_plugin", module)
    ep = metadata.EntryPoint(name="fake", value="fake_trellis2_plugin:setup", group=reg.ENTRY_POINT_GROUP)

    def fake_entry_points(**kwargs):
        assert kwargs.get("group") == reg.ENTRY_POINT_GROUP
        return [ep]

    monkeypatch.setattr(reg.metadata, "entry_points", fake_entry_points)
    monkeypatch.setattr(reg, "_entry_points_loaded", False)
    assert target.get("from_plugin") == "hello"


def test_broken_entry_point_is_skipped_not_fatal(monkeypatch, caplog):
    target = reg.Registry("test_kind_broken_ep")
    target.add("fine", 1)
    ep = metadata.EntryPoint(name="broken", value="module_that_does_not_exist_xyz", group=reg.ENTRY_POINT_GROUP)
    monkeypatch.setattr(reg.metadata, "entry_points", lambda **kw: [ep])
    monkeypatch.setattr(reg, "_entry_points_loaded", False)
    assert target.names() == ["fine"]
    assert any("broken" in r.message for r in caplog.records)


def test_get_registry_lists_kinds():
    assert reg.get_registry("sparse_conv_backend") is reg.SPARSE_CONV_BACKENDS
    with pytest.raises(reg.UnknownPluginError, match="known kinds"):
        reg.get_registry("no_such_kind")


def _module_file(tmp_path, monkeypatch, name: str, body: str) -> str:
    (tmp_path / f"{name}.py").write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, name, raising=False)
    return name


def test_a_broken_builtin_module_shows_its_import_error(tmp_path, monkeypatch):
    module = _module_file(tmp_path, monkeypatch, "t2_broken_builtin", "import trellis2.no_such_module_here\n")
    r = reg.Registry("test_kind_broken_builtin", (module,))
    with pytest.raises(ModuleNotFoundError, match="trellis2.no_such_module_here"):
        r.get("anything")


def test_a_missing_optional_dependency_is_named_in_the_unknown_name_message(tmp_path, monkeypatch):
    module = _module_file(tmp_path, monkeypatch, "t2_optional_builtin", "import t2_optional_package_xyz\n")
    r = reg.Registry("test_kind_optional_builtin", (module,))
    r.add("present", 1)
    with pytest.raises(reg.UnknownPluginError) as err:
        r.get("absent")
    assert "present" in str(err.value) and "t2_optional_package_xyz" in str(err.value)
    assert "pip install t2_optional_package_xyz" in str(err.value)
