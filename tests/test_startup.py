"""Start-up of the command lines: every tool's and CLI's ``--help`` answers without importing torch or
Lightning, a data-preparation rerun with nothing to do imports neither, and Ctrl-C during start-up exits
130 without a traceback.

Each command runs under ``python -X importtime`` (which lists every module the process imported); the wall
times are printed, not asserted (they depend on the machine). ``python tests/test_startup.py`` prints the
table with best-of-3 wall times.
"""

from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LIGHTNING = ("lightning", "pytorch_lightning")

# label -> arguments of ``python``; each must exit 0 without importing torch or Lightning
HELP_COMMANDS = {
    **{f"tools/{p.name} --help": [str(p), "--help"] for p in sorted((REPO / "tools").glob("*.py"))},
    **{f"-m {m} --help": ["-m", m, "--help"]
       for m in ("trellis2.generate", "trellis2.data.prepare", "trellis2.app", "trellis2.data.synthetic")},
}
# measured and printed only: the training entry point (its checks run before torch loads)
MEASURED_COMMANDS = {
    "-m trellis2.train --help": ["-m", "trellis2.train", "--help"],
    "-m trellis2.train no_such_key=1 (config error)": ["-m", "trellis2.train", "no_such_key=1"],
}


def _env() -> dict:
    # this checkout's package, whether or not it is the installed one
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}


def _imported(stderr: str) -> set[str]:
    """Module names of a ``-X importtime`` report (``import time: self | cumulative | name``)."""
    return set(re.findall(r"^import time:\s+\d+ \|\s+\d+ \|\s+(\S+)\s*$", stderr, re.M))


def run_command(args: list[str], cwd: Path) -> tuple[float, subprocess.CompletedProcess, set[str]]:
    """``(wall seconds, completed process, imported modules)`` of ``python -X importtime ARGS``."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-X", "importtime", *args], cwd=cwd, env=_env(), capture_output=True,
                          text=True, timeout=300)
    return time.perf_counter() - start, proc, _imported(proc.stderr)


def _row(label: str, wall: float, proc, modules: set[str]) -> str:
    return (f"{label:<52} {wall:6.2f} s  exit {proc.returncode:<3} torch {'yes' if 'torch' in modules else 'no ':<3} "
            f"Lightning {'yes' if any(m in modules for m in LIGHTNING) else 'no'}")


def test_help_imports_neither_torch_nor_lightning(tmp_path):
    rows, problems = [], []
    for label, args in {**HELP_COMMANDS, **MEASURED_COMMANDS}.items():
        wall, proc, modules = run_command(args, tmp_path)
        rows.append(_row(label, wall, proc, modules))
        if label not in HELP_COMMANDS:
            continue
        if proc.returncode != 0:
            problems.append(f"{label}: exit {proc.returncode}\n{proc.stderr[-2000:]}")
        for heavy in ("torch", *LIGHTNING):
            if heavy in modules:
                problems.append(f"{label}: imports {heavy}")
    table = "\n".join(rows)
    print(f"\nload average {os.getloadavg()[0]:.1f}\n{table}")
    assert not problems, "\n".join(problems) + "\n\n" + table


# what the inference and data-preparation command lines run on: none of it may import Lightning
LIGHTNING_FREE_MODULES = ("trellis2.pipelines", "trellis2.generate.runner", "trellis2.app.adapter",
                          "trellis2.metrics.evaluate", "trellis2.data.prepare", "trellis2.data.stages",
                          "trellis2.data.checks", "trellis2.ovoxel.export")


def test_inference_and_preparation_modules_import_no_lightning(tmp_path):
    _, proc, modules = run_command(["-c", "import " + ", ".join(LIGHTNING_FREE_MODULES)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not set(LIGHTNING) & modules


def _two_meshes(folder: Path) -> Path:
    import trimesh

    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=2, radius=0.4).export(folder / "ball.ply")
    trimesh.creation.box(extents=(0.5, 0.4, 0.3)).export(folder / "box.stl")
    return folder


def test_prepare_rerun_with_nothing_to_do_imports_neither_torch_nor_lightning(tmp_path):
    from trellis2.data.prepare import PrepareConfig, prepare

    meshes = _two_meshes(tmp_path / "meshes")
    out = tmp_path / "shards"
    settings = {"resolutions": [16], "num_views": 0, "material": False, "progress": False}
    assert prepare(PrepareConfig(inputs=[str(meshes)], output=str(out), **settings))["processed"] == 2
    wall, proc, modules = run_command(["-m", "trellis2.data.prepare", f"inputs=[{meshes}]", f"output={out}",
                                       *(f"{k}={v}" for k, v in settings.items())], tmp_path)
    print(f"\n{_row('no-op prepare rerun (2 meshes)', wall, proc, modules)}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "prepared 0 new samples" in proc.stdout and "skipped 2 done" in proc.stdout
    assert not {"torch", *LIGHTNING} & modules


def _interrupt_during_torch_import(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Run ``python -X importtime ARGS``, send SIGINT once torch has started loading (the report lists a module
    as it finishes: a ``torch.*`` line comes while ``torch`` itself is still importing)."""
    proc = subprocess.Popen([sys.executable, "-X", "importtime", *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if re.search(r"\|\s+torch\.\S+\s*$", line):
            proc.send_signal(signal.SIGINT)
            break
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, "".join(seen) + err)


def _interrupt_commands(tmp_path: Path) -> dict[str, list[str]]:
    meshes = _two_meshes(tmp_path / "meshes")
    return {
        "generate": ["-m", "trellis2.generate", f"image={meshes / 'ball.png'}", f"pipeline={tmp_path}",
                     f"output={tmp_path / 'out'}"],
        "prepare": ["-m", "trellis2.data.prepare", f"inputs=[{meshes}]", f"output={tmp_path / 'shards'}",
                    "resolutions=[16]", "num_views=0", "progress=false"],
        "app": ["-m", "trellis2.app", "--pipeline", str(tmp_path)],
        "tool": [str(REPO / "tools" / "eval_recon.py"), "--meshes", str(meshes), "--resolution", "16",
                 "--out", str(tmp_path / "eval")],
    }


@pytest.mark.parametrize("command", ["generate", "prepare", "app", "tool"])
def test_ctrl_c_during_start_up_exits_130_without_a_traceback(command, tmp_path):
    if command == "app" and importlib.util.find_spec("gradio") is None:
        pytest.skip("the web demo needs the [app] extra (gradio)")
    proc = _interrupt_during_torch_import(_interrupt_commands(tmp_path)[command], tmp_path)
    report = proc.stderr[-3000:]
    assert re.search(r"\|\s+torch\.\S+\s*$", proc.stderr, re.M), f"torch never started loading:\n{report}"
    assert proc.returncode == 130, report
    assert "Traceback" not in proc.stderr and "interrupted" in proc.stderr, report


if __name__ == "__main__":  # the start-up table, best of 3 wall times (without -X importtime)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        print(f"load average {os.getloadavg()[0]:.1f}")
        for label, args in {**HELP_COMMANDS, **MEASURED_COMMANDS}.items():
            _, proc, modules = run_command(args, Path(tmp))
            walls = []
            for _ in range(3):
                start = time.perf_counter()
                subprocess.run([sys.executable, *args], cwd=tmp, env=_env(), capture_output=True)
                walls.append(time.perf_counter() - start)
            print(_row(label, min(walls), proc, modules), flush=True)
