"""``python -m trellis2.generate`` as a user types it, answered before torch loads: ``--help`` and a
misspelled key."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# run the module, then say whether torch was imported (the answer must come without it)
_RUN = ("import runpy, sys\nsys.argv = ['trellis2.generate', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('trellis2.generate', run_name='__main__')\n"
        "finally:\n    print('torch loaded' if 'torch' in sys.modules else 'no torch', file=sys.stderr)")


def _generate(repo_root, cwd, *args):
    env = {**os.environ, "PYTHONPATH": str(repo_root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-c", _RUN, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("flag", ["--help", "--hydra-help"])
def test_help_lists_generates_settings_only(repo_root, tmp_path, flag):
    proc = _generate(repo_root, tmp_path, "image=a.png", flag)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "no torch"
    for setting in ("image:", "pipeline:", "texture_size:", "decimation_target:", "samplers:", "device:"):
        assert setting in proc.stdout
    for training in ("model_preset", "callbacks", "experiment", "debug_setup", "Configuration groups", "trainer"):
        assert training not in proc.stdout, training


def test_a_misspelled_key_exits_2_with_one_line_before_torch(repo_root, tmp_path):
    proc = _generate(repo_root, tmp_path, "image=a.png", "pipeline=p", "texure_size=512")
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert lines == ["trellis2.generate: texure_size: not a setting (did you mean 'texture_size'? --help lists them)",
                     "no torch"]
    assert not (tmp_path / "outputs").exists()
