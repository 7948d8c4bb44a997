import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trellis2.data.prepare import PrepareConfig, discover_inputs, load_config, prepare
from trellis2.data.shards import list_shards, read_manifest, scan_shards
from trellis2.data.synthetic import make_asset, write_synthetic_assets

REPO = Path(__file__).resolve().parents[2]




def test_discover_inputs_folder_glob_csv(tmp_path):
    a = tmp_path / "a"
    a.mkdir()
    (a / "sub").mkdir()
    for name in ("x.glb", "sub/y.OBJ", "notes.txt", "tex.png"):
        (a / name).write_bytes(b"1")
    (tmp_path / "z.stl").write_bytes(b"2")
    csv = tmp_path / "list.csv"
    csv.write_text("path,score,split\nz.stl,4.5,val\na/x.glb,,\n")
    found = discover_inputs([str(a), str(tmp_path / "*.stl"), str(csv)])
    names = sorted(Path(r["path"]).name for r in found)
    assert names == ["x.glb", "y.OBJ", "z.stl"]
    by_name = {Path(r["path"]).name: r for r in discover_inputs([str(csv)])}
    assert by_name["z.stl"]["score"] == 4.5 and by_name["z.stl"]["split"] == "val"
    assert by_name["x.glb"]["score"] is None
    with pytest.raises(FileNotFoundError):
        discover_inputs([str(tmp_path / "nope")])


def test_config_file_then_overrides(tmp_path):
    cfg_file = tmp_path / "p.yaml"
    cfg_file.write_text("inputs: [a]\nresolutions: [64]\nnum_views: 2\n")
    cfg = load_config(["--config", str(cfg_file), "num_views=3", "output=o"])
    assert cfg.resolutions == [64] and cfg.num_views == 3 and cfg.output == "o" and cfg.inputs == ["a"]
    with pytest.raises(Exception):
        load_config(["inputs=[a]", "resolutions=[48]"])  # not a power of two
    with pytest.raises(Exception):
        load_config(["inputs=[a]", "no_such_key=1"])


def _broken_inputs(d: Path) -> dict:
    d.mkdir(parents=True, exist_ok=True)
    good = make_asset(0, 0).glb
    (d / "good.glb").write_bytes(good)
    (d / "truncated.glb").write_bytes(good[: len(good) // 2])
    (d / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    (d / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                                 "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    (d / "readme.obj").write_text("This is a text file, not a mesh.\n")
    (d / "notex.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd textures/gone.png\n")
    (d / "notex.obj").write_text("mtllib notex.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                 "usemtl m\nf 1/1 2/2 3/3\n")
    return {  # file -> (stage, words the reason must contain)
        "truncated.glb": ("check", "truncated"),
        "nan.obj": ("load", "nan"),
        "empty.ply": ("load", "empty"),
        "readme.obj": ("check", "not an OBJ mesh"),
        "notex.obj": ("check", "gone.png"),
    }


def test_broken_inputs_each_recorded_with_a_reason(tmp_path):
    expected = _broken_inputs(tmp_path / "in")
    summary = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(tmp_path / "out"),
                                    resolutions=[32], num_views=1, view_size=32, progress=False))
    failures = {Path(r["source"]).name: r for r in
                map(json.loads, (tmp_path / "out" / "failures.jsonl").read_text().splitlines())}
    assert set(failures) == set(expected), failures
    for name, (stage, words) in expected.items():
        assert failures[name]["stage"] == stage, failures[name]
        assert words.lower() in failures[name]["reason"].lower(), failures[name]
    assert summary["processed"] == 1 and summary["failed"] == len(expected)
    rows = read_manifest(tmp_path / "out")
    assert [Path(r["source"]).name for r in rows] == ["good.glb"]


def _run_prepare_cli(args, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "trellis2.data.prepare", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


@pytest.mark.slow
def test_kill_midway_then_rerun_completes_without_duplicates(tmp_path):
    assets = tmp_path / "assets"
    write_synthetic_assets(assets, num=10, seed=1, progress=False)
    out = tmp_path / "out"
    args = [f"inputs=[{assets}]", f"output={out}", "resolutions=[32]", "num_views=1", "view_size=32",
            "shard_max_samples=2", "val_fraction=0.2", "progress=false", "workers=1"]
    proc = _run_prepare_cli(args)
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.glob("*.index.json")):
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)  # no chance to commit anything
    proc.wait()
    committed_before = scan_shards(out, clean=False).done_keys
    assert 0 < len(committed_before) < 10

    rerun = _run_prepare_cli(args)
    log = rerun.communicate(timeout=300)[0]
    assert rerun.returncode == 0, log
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped_done"] == len(committed_before)
    scan = scan_shards(out, clean=False)
    assert not scan.duplicates and not scan.removed
    assert summary["total_samples"] + summary["total_failures"] == 10
    # every sample once across all shards, and the manifest agrees
    import tarfile

    keys = []
    for split in ("train", "val"):
        for shard in list_shards(out, split):
            with tarfile.open(shard) as t:
                keys += [n.split(".", 1)[0] for n in t.getnames() if n.endswith(".meta.json")]
    assert len(keys) == len(set(keys)) == summary["total_samples"]
    assert sorted(keys) == sorted(r["key"] for r in read_manifest(out))

    again = _run_prepare_cli(args)
    assert again.wait(timeout=120) == 0
    s3 = json.loads((out / "summary.json").read_text())
    assert s3["processed"] == 0 and s3["skipped_done"] == summary["total_samples"]


