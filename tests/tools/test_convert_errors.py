"""tools/convert.py refuses bad inputs with one clear line and a non-zero status, using the same
checks as ``trellis2.data.prepare``."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from trellis2.data.checks import inspect_asset_file

REPO = Path(__file__).resolve().parents[2]


def _cli():
    spec = importlib.util.spec_from_file_location("convert_tool", REPO / "tools" / "convert.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tri_gltf(folder: Path, image: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    (folder / "tri.bin").write_bytes(pos.tobytes() + uv.tobytes())
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "material": 0}]}],
           "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}} if image else {}}],
           "buffers": [{"uri": "tri.bin", "byteLength": 60}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 24}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                          "min": [0, 0, 0], "max": [1, 1, 0]},
                         {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"}]}
    if image:
        doc["images"] = [{"uri": image}]
        doc["textures"] = [{"source": 0}]
    path = folder / "tri.gltf"
    path.write_text(json.dumps(doc))
    return path


def _bad_inputs(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, words the error line must contain)."""
    missing_tex = _tri_gltf(tmp_path / "tex", image="albedo.png")
    missing_bin = _tri_gltf(tmp_path / "bin")
    (tmp_path / "bin" / "tri.bin").unlink()
    cloud = tmp_path / "cloud.ply"
    cloud.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                     "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    empty = tmp_path / "empty.glb"
    empty.write_bytes(b"")
    line = tmp_path / "line.obj"
    line.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")            # zero area: no voxels
    return {"missing texture": (missing_tex, "albedo.png"), "missing bin": (missing_bin, "tri.bin"),
            "point cloud": (cloud, "no faces"), "0-byte glb": (empty, "empty file"),
            "zero voxels": (line, "no voxels")}


@pytest.mark.parametrize("case", ["missing texture", "missing bin", "point cloud", "0-byte glb", "zero voxels"])
def test_bad_input_is_one_line_and_a_nonzero_status(tmp_path, capsys, case):
    path, words = _bad_inputs(tmp_path)[case]
    out = tmp_path / "out.ovx"
    status = _cli().main(["to-ovoxel", str(path), str(out), "-r", "16"])
    err = capsys.readouterr().err.strip()
    assert status != 0, case
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert words in err.lower() and path.name in err, err
    assert not out.exists()                                            # nothing written


def test_prepare_and_convert_reject_the_same_file_for_the_same_reason(tmp_path, capsys):
    path = _tri_gltf(tmp_path / "tex", image="albedo.png")
    with pytest.raises(Exception) as info:
        inspect_asset_file(path)                                         # prepare's check stage
    assert _cli().main(["to-ovoxel", str(path), str(tmp_path / "o.ovx"), "-r", "16"]) != 0
    assert str(info.value) in capsys.readouterr().err
