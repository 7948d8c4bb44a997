"""``prepare`` under interruption, unreadable inputs, glTF resource variants and small datasets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from trellis2.data import shards as shards_module
from trellis2.data.prepare import PrepareConfig, finished, prepare
from trellis2.data.shards import list_shards, read_manifest, scan_shards
from trellis2.data.synthetic import write_synthetic_assets

REPO = Path(__file__).resolve().parents[2]
TINY = dict(resolutions=[16], num_views=0, material=False, progress=False)


def _failures(out: Path) -> dict:
    path = out / "failures.jsonl"
    if not path.is_file():
        return {}
    return {Path(r["source"]).name: r for r in map(json.loads, path.read_text().splitlines())}


# --- item 1: Ctrl-C and the caller's process state -------------------------------------------------


def test_in_process_run_leaves_signals_threads_and_env_alone(tmp_path, monkeypatch):
    write_synthetic_assets(tmp_path / "in", num=2, seed=3, progress=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")

    def handler(signum, frame):  # the caller's own handler must survive the run
        raise KeyboardInterrupt

    previous_handler = signal.signal(signal.SIGINT, handler)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        summary = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(tmp_path / "out"),
                                        workers=1, threads_per_worker=1, **TINY))
        assert summary["processed"] == 2
        assert signal.getsignal(signal.SIGINT) is handler
        assert torch.get_num_threads() == 3
        assert os.environ["OMP_NUM_THREADS"] == "3"
    finally:
        torch.set_num_threads(previous_threads)
        signal.signal(signal.SIGINT, previous_handler)


def test_ctrl_c_in_process_commits_what_finished(tmp_path, ctrl_c_at_sample):
    """A KeyboardInterrupt in the middle of the (in-process) run stops it; finished samples are committed."""
    write_synthetic_assets(tmp_path / "in", num=4, seed=4, progress=False)
    ctrl_c_at_sample(3)
    out = tmp_path / "out"
    summary = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(out), workers=1, **TINY))
    assert summary["interrupted"] and summary["processed"] == 2 and summary["total_samples"] == 2
    assert not _failures(out)                      # the interrupted asset is not a failure
    assert not finished(out)                       # a manifest, but not a finished dataset
    ctrl_c_at_sample(None)
    again = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(out), workers=1, **TINY))
    assert again["skipped_done"] == 2 and again["processed"] == 2 and again["total_samples"] == 4
    assert finished(out)


def _run_prepare_cli(args):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "trellis2.data.prepare", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.slow
def test_sigint_stops_the_default_single_worker_cli_promptly(tmp_path):
    assets = tmp_path / "assets"
    write_synthetic_assets(assets, num=12, seed=5, progress=False)
    out = tmp_path / "out"
    args = [f"inputs=[{assets}]", f"output={out}", "resolutions=[32]", "num_views=0", "material=false",
            "shard_max_samples=1", "progress=false"]                          # workers=1: the default
    proc = _run_prepare_cli(args)
    deadline = time.time() + 180
    while time.time() < deadline and not list(out.glob("*.index.json")) and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[0]
    t0 = time.time()
    proc.send_signal(signal.SIGINT)
    log = proc.communicate(timeout=120)[0]
    # an ignored SIGINT lets the run finish all 12 assets with status 0; a handled one stops within the
    # asset being processed (the rest of the wait is the interpreter's exit on a loaded machine)
    assert proc.returncode == 130, log
    assert time.time() - t0 < 60, log
    committed = scan_shards(out, clean=False).done_keys
    assert 0 < len(committed) < 12, log

    rerun = _run_prepare_cli(args)
    log = rerun.communicate(timeout=300)[0]
    assert rerun.returncode == 0, log
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped_done"] == len(committed) and summary["total_samples"] == 12
    keys = []
    for split in ("train", "val"):
        for shard in list_shards(out, split):
            with tarfile.open(shard) as t:
                keys += [n.split(".", 1)[0] for n in t.getnames() if n.endswith(".meta.json")]
    assert len(keys) == len(set(keys)) == 12


# --- item 2: unreadable inputs are per-asset failures ----------------------------------------------


def test_unreadable_and_dangling_files_are_failures_not_aborts(tmp_path, monkeypatch):
    inp = tmp_path / "in"
    paths = write_synthetic_assets(inp, num=3, seed=6, progress=False)
    locked = paths[1]
    (inp / "gone.glb").symlink_to(inp / "no_such_target.glb")               # a dangling link
    real_open = open

    def guarded_open(file, *a, **kw):
        if Path(file) == locked:
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *a, **kw)

    monkeypatch.setattr(shards_module, "open", guarded_open, raising=False)
    out = tmp_path / "out"
    summary = prepare(PrepareConfig(inputs=[str(inp)], output=str(out), **TINY))
    fails = _failures(out)
    assert set(fails) == {locked.name, "gone.glb"}, fails
    assert fails[locked.name]["stage"] == "hash" and "permission denied" in fails[locked.name]["reason"].lower()
    assert fails[locked.name]["error_type"] == "PermissionError"
    assert summary["processed"] == 2 and summary["total_failures"] == 2

    # once readable, the rerun processes it and forgets the stale hash failure
    monkeypatch.setattr(shards_module, "open", real_open, raising=False)
    (inp / "gone.glb").unlink()
    again = prepare(PrepareConfig(inputs=[str(inp)], output=str(out), **TINY))
    assert again["processed"] == 1 and again["total_samples"] == 3 and again["total_failures"] == 0
    assert not _failures(out)


# --- item 5: glTF assets that share their JSON but not their resources -----------------------------


def _tetra_gltf(folder: Path, bin_name: str = "mesh.bin", image: str | None = None, scale: float = 1.0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pos = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32) * scale).astype(np.float32)
    idx = np.array([0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3], np.uint16)
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float32)
    blob = pos.tobytes() + idx.tobytes() + uv.tobytes()
    (folder / bin_name).write_bytes(blob)
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 2}, "indices": 1,
                                    **({"material": 0} if image else {})}]}],
        "buffers": [{"uri": bin_name, "byteLength": len(blob)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 48},
                        {"buffer": 0, "byteOffset": 48, "byteLength": 24},
                        {"buffer": 0, "byteOffset": 72, "byteLength": 32}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
                       "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
                      {"bufferView": 1, "componentType": 5123, "count": 12, "type": "SCALAR"},
                      {"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC2"}],
    }
    if image:
        doc["images"] = [{"uri": image}]
        doc["textures"] = [{"source": 0}]
        doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    path = folder / "model.gltf"
    path.write_text(json.dumps(doc))
    return path


def _png(path: Path, rgb) -> None:
    from PIL import Image

    Image.new("RGB", (4, 4), tuple(rgb)).save(path)


def test_gltf_key_covers_every_referenced_file(tmp_path):
    from trellis2.data.shards import asset_key

    a = _tetra_gltf(tmp_path / "a", image="tex.png")
    _png(tmp_path / "a" / "tex.png", (255, 0, 0))
    b = _tetra_gltf(tmp_path / "b", image="tex.png")
    _png(tmp_path / "b" / "tex.png", (0, 255, 0))                           # same JSON, other texture
    c = _tetra_gltf(tmp_path / "c", scale=2.0, image="tex.png")
    _png(tmp_path / "c" / "tex.png", (255, 0, 0))
    d = _tetra_gltf(tmp_path / "d", image="tex.png")
    _png(tmp_path / "d" / "tex.png", (255, 0, 0))                           # a true copy of a
    assert a.read_bytes() == b.read_bytes()
    keys = {p.parent.name: asset_key(p) for p in (a, b, c, d)}
    assert keys["a"] != keys["b"] and keys["a"] != keys["c"] and keys["a"] == keys["d"]
    # a file without references keeps the plain file hash (existing datasets keep their keys)
    glb = tmp_path / "x.glb"
    write_synthetic_assets(tmp_path / "g", num=1, progress=False)[0].rename(glb)
    assert asset_key(glb) == shards_module.sha256_file(glb)


def test_gltf_variants_with_the_same_json_are_all_prepared(tmp_path):
    _tetra_gltf(tmp_path / "in" / "one", scale=1.0)
    two = _tetra_gltf(tmp_path / "in" / "two", scale=1.0)
    (two.parent / "mesh.bin").write_bytes(
        (np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 3]], np.float32)).tobytes()
        + (tmp_path / "in" / "one" / "mesh.bin").read_bytes()[48:])
    out = tmp_path / "out"
    summary = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(out), **TINY))
    assert summary["duplicates"] == [] and summary["processed"] == 2, summary
    counts = sorted(r["num_voxels_16"] for r in read_manifest(out))
    assert counts[0] != counts[1]                                           # two different shapes


# --- item 7: small datasets keep a validation split ------------------------------------------------


def test_small_dataset_keeps_one_validation_asset(tmp_path):
    paths = write_synthetic_assets(tmp_path / "in", num=15, seed=7, progress=False)
    from trellis2.data.shards import split_for_key

    asset_key = getattr(shards_module, "asset_key", shards_module.sha256_file)  # the key before glTF resources

    assert all(split_for_key(asset_key(p), 0.01) == "train" for p in paths)   # the hash rule alone: none
    out = tmp_path / "out"
    summary = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(out), **TINY))
    assert summary["samples_per_split"] == {"train": 14, "val": 1}, summary
    again = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(out), **TINY))
    assert again["samples_per_split"] == {"train": 14, "val": 1} and again["processed"] == 0
    # val_fraction=0 asks for no validation split and gets none
    none = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(tmp_path / "out0"),
                                 val_fraction=0.0, **TINY))
    assert none["samples_per_split"] == {"train": 15}


def test_validation_asset_is_not_lost_when_the_first_choice_fails(tmp_path, monkeypatch):
    from trellis2.data import stages
    from trellis2.data.shards import asset_key, split_score

    paths = write_synthetic_assets(tmp_path / "in", num=6, seed=7, progress=False)
    first_choice = min(paths, key=lambda p: split_score(asset_key(p)))
    real_call = stages.OVoxelSampleBuilder.__call__

    def failing(self, task):
        if Path(task.path) == first_choice:
            raise stages.StageFailure("convert", ValueError("broken on purpose"))
        return real_call(self, task)

    monkeypatch.setattr(stages.OVoxelSampleBuilder, "__call__", failing)
    out = tmp_path / "out"
    summary = prepare(PrepareConfig(inputs=[str(tmp_path / "in")], output=str(out), **TINY))
    assert summary["samples_per_split"] == {"train": 4, "val": 1} and summary["failed"] == 1, summary
    val = [r for r in read_manifest(out) if r["split"] == "val"]
    assert Path(val[0]["source"]) != first_choice
    # the split in the sample's own meta.json agrees with the manifest
    with tarfile.open(list_shards(out, "val")[0]) as t:
        meta = json.loads(t.extractfile([n for n in t.getnames() if n.endswith(".meta.json")][0]).read())
    assert meta["split"] == "val"


def test_a_missing_input_or_an_unwritable_output_is_one_line_exit_2_leaving_nothing(tmp_path, capsys):
    from trellis2.data.prepare import main

    out = tmp_path / "out"
    assert main([f"inputs=[{tmp_path / 'no_such_dir'}]", f"output={out}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no_such_dir" in err, err
    assert not out.exists()  # nothing written for a mistyped input
    assert main([f"inputs=[{tmp_path / 'meshes' / '*.fbx'}]", f"output={out}"]) == 2
    assert "matches no files" in capsys.readouterr().err and not out.exists()
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    (tmp_path / "meshes").mkdir()
    assert main([f"inputs=[{tmp_path / 'meshes'}]", f"output={blocker / 'out'}"]) == 2  # a file where a folder goes
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot be written" in err, err


def test_no_input_file_at_all_is_a_warning_and_exit_1(tmp_path, caplog):
    from trellis2.data.prepare import main

    empty, unsupported = tmp_path / "empty", tmp_path / "unsupported"
    empty.mkdir()
    unsupported.mkdir()
    (unsupported / "chair.fbx").write_bytes(b"x")
    for folder in (empty, unsupported):
        caplog.clear()
        assert main([f"inputs=[{folder}]", f"output={tmp_path / ('out_' + folder.name)}", "progress=false"]) == 1
        assert "no input file found" in caplog.text and ".glb" in caplog.text, caplog.text
