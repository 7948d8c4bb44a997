import struct

import pytest

from trellis2.data.checks import inspect_asset_file
from trellis2.data.synthetic import make_asset
from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES
from trellis2.ovoxel.errors import CorruptAssetError, MissingResourceError, UnsupportedFormatError


def test_truncated_glb(tmp_path):
    glb = make_asset(0, 0).glb
    p = tmp_path / "t.glb"
    p.write_bytes(glb[: len(glb) // 2])
    with pytest.raises(CorruptAssetError, match="truncated"):
        inspect_asset_file(p)
    p.write_bytes(glb)
    assert inspect_asset_file(p) == []


def test_text_file_named_obj(tmp_path):
    p = tmp_path / "notes.obj"
    p.write_text("this is not a mesh\njust some notes\n")
    with pytest.raises(CorruptAssetError, match="not an OBJ mesh"):
        inspect_asset_file(p)


def test_missing_texture_referenced_by_mtl(tmp_path):
    (tmp_path / "m.mtl").write_text("newmtl a\nKd 1 1 1\nmap_Kd -s 1 1 1 textures/missing file.png\n")
    p = tmp_path / "m.obj"
    p.write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\n")
    with pytest.raises(MissingResourceError, match="missing file.png"):
        inspect_asset_file(p)
    (tmp_path / "textures").mkdir()
    (tmp_path / "textures" / "missing file.png").write_bytes(b"x")
    assert inspect_asset_file(p) == []


def test_dangling_mtllib_is_only_a_warning(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    warnings = inspect_asset_file(p)
    assert len(warnings) == 1 and "gone.mtl" in warnings[0]


def test_gltf_with_missing_buffer(tmp_path):
    p = tmp_path / "a.gltf"
    p.write_text('{"asset": {"version": "2.0"}, "buffers": [{"uri": "a.bin", "byteLength": 12}]}')
    with pytest.raises(MissingResourceError, match="a.bin"):
        inspect_asset_file(p)


def test_truncated_binary_stl_and_unknown_extension(tmp_path):
    p = tmp_path / "a.stl"
    p.write_bytes(b"\0" * 80 + struct.pack("<I", 10) + b"\0" * 100)
    with pytest.raises(CorruptAssetError, match="truncated binary STL"):
        inspect_asset_file(p)
    q = tmp_path / "a.fbx"
    q.write_bytes(b"x")
    with pytest.raises(UnsupportedFormatError):
        inspect_asset_file(q)


def test_shared_meshes_pass(shared_meshes):

    paths = [p for p in sorted(shared_meshes.iterdir()) if p.suffix.lower() in SUPPORTED_SUFFIXES]
    assert len(paths) >= 10
    for p in paths:
        inspect_asset_file(p)


@pytest.mark.parametrize("suffix", SUPPORTED_SUFFIXES)
def test_every_loader_format_has_a_container_check(tmp_path, suffix):
    """A format the loader accepts is inspected, not rejected as unsupported (one list of formats)."""
    p = tmp_path / f"garbage{suffix}"
    p.write_bytes(b"\x00not a mesh\x00" * 4)
    with pytest.raises(CorruptAssetError):
        inspect_asset_file(p)


def test_a_large_file_that_is_not_a_mesh_is_refused_from_its_first_bytes(tmp_path, monkeypatch):
    import pathlib

    from trellis2.data.checks import referenced_files

    sparse_obj, not_glb, not_stl = tmp_path / "big.obj", tmp_path / "big.glb", tmp_path / "big.stl"
    for path in (sparse_obj, not_glb, not_stl):
        with open(path, "wb") as f:
            f.truncate(256 * 1024**2)  # 256 MB of zeros, sparse on disk

    def whole_read(self):
        raise AssertionError(f"{self.name} was read whole")

    monkeypatch.setattr(pathlib.Path, "read_bytes", whole_read)
    monkeypatch.setattr(pathlib.Path, "read_text", whole_read)
    with pytest.raises(CorruptAssetError, match="binary data"):
        inspect_asset_file(sparse_obj)
    assert referenced_files(sparse_obj) == []
    with pytest.raises(CorruptAssetError, match="not a GLB"):
        inspect_asset_file(not_glb)
    assert inspect_asset_file(not_stl) == []  # a binary STL header claiming 0 triangles: read 4 KiB, no more
