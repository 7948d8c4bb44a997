"""tools/make_tiny_pipeline.py: the tiny pipeline and, with ``--adapted``, a pipeline.yaml over it with adapters on
the stages asked for; an unknown stage is refused before anything is written."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from trellis2.pipelines import read_pipeline_spec
from trellis2.pipelines.release import STAGE_FLOW_MODELS

TOOL = Path(__file__).resolve().parents[2] / "tools" / "make_tiny_pipeline.py"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tool():
    spec = importlib.util.spec_from_file_location("make_tiny_pipeline", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_adapted_writes_adapters_on_the_stages_asked_for(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        _tool().main([str(tmp_path / "base"), "--adapted", str(tmp_path / "lora"), "--adapted-stages", "shape"])
    assert exit_.value.code == 2 and "unknown stage(s) ['shape']" in capsys.readouterr().err
    assert not (tmp_path / "base").exists()
    assert _tool().main([str(tmp_path / "base"), "--steps", "2", "--adapted", str(tmp_path / "lora"),
                         "--adapted-stages", "sparse_structure,tex_slat"]) == 0
    spec = read_pipeline_spec(tmp_path / "lora")
    assert set(spec.adapters) == {*STAGE_FLOW_MODELS["sparse_structure"], *STAGE_FLOW_MODELS["tex_slat"]}
    assert spec.adapter_stages() == {"sparse_structure": 1.0, "tex_slat": 1.0}
    assert spec.model_path("shape_slat_decoder") == read_pipeline_spec(tmp_path / "base").model_path("shape_slat_decoder")
