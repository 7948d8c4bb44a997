"""File-level checks of raw assets before they are loaded.

Mesh loaders are lenient: trimesh turns a truncated GLB into a trimmed scene or an exception deep inside
its parser, a text file named ``.obj`` into an empty mesh, and a missing texture into a warning and an
untextured mesh. Data preparation wants each of these recorded as a failure with a reason a person can act
on, so :func:`inspect_asset_file` inspects the container before any loader sees it, raising the asset
errors of :mod:`trellis2.ovoxel.errors`; :func:`trellis2.ovoxel.convert.check_mesh_arrays` checks the
arrays a loader produced.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Iterator
from urllib.parse import unquote

from trellis2.ovoxel.asset import check_asset_file, read_gltf_json
from trellis2.ovoxel.errors import CorruptAssetError, EmptyOVoxelError, MissingResourceError, UnsupportedFormatError

__all__ = [
    "MISSING_MATERIAL_LIBRARY",
    "inspect_asset_file",
    "check_voxel_count",
    "referenced_files",
]

# warning prefix of an OBJ whose material library is missing: its geometry is used, its "material" (a
# loader default) is not
MISSING_MATERIAL_LIBRARY = "material library"


def _is_external_uri(uri: str) -> bool:
    return not uri.startswith("data:") and "://" not in uri


def _gltf_uris(doc: dict) -> Iterator[tuple[str, int, str]]:
    """(kind, index, uri) of every buffer and image that lives in a file of its own."""
    for kind in ("buffers", "images"):
        for i, entry in enumerate(doc.get(kind, []) or []):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if uri and _is_external_uri(uri):
                yield kind, i, uri


def _check_gltf_json(doc: dict, base: Path, name: str) -> None:
    if not isinstance(doc, dict) or "asset" not in doc:
        raise CorruptAssetError(f"{name}: glTF JSON has no 'asset' object")
    for kind, i, uri in _gltf_uris(doc):
        if not (base / unquote(uri)).is_file():
            raise MissingResourceError(f"{name}: {kind[:-1]} {i} references missing file {uri!r}")


def _check_glb(path: Path) -> None:
    name, size = path.name, path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(12)  # the header first: a large file that is not a GLB is refused without reading it
    if len(head) < 12:
        raise CorruptAssetError(f"{name}: {len(head)} bytes is too short for a GLB header")
    magic, version, length = struct.unpack_from("<4sII", head, 0)
    if magic != b"glTF":
        raise CorruptAssetError(f"{name}: not a GLB file (magic {magic!r}, expected b'glTF')")
    if version != 2:
        raise UnsupportedFormatError(f"{name}: GLB version {version}, only version 2 is supported")
    if length != size:
        raise CorruptAssetError(f"{name}: truncated or padded GLB: header says {length} bytes, file has {size}")
    data = path.read_bytes()
    offset, chunks = 12, []
    while offset < length:
        if offset + 8 > length:
            raise CorruptAssetError(f"{name}: truncated GLB chunk header at byte {offset}")
        chunk_len, chunk_type = struct.unpack_from("<I4s", data, offset)
        if offset + 8 + chunk_len > length:
            raise CorruptAssetError(f"{name}: GLB chunk {chunk_type!r} at byte {offset} runs past the end of the file")
        chunks.append((chunk_type, data[offset + 8: offset + 8 + chunk_len]))
        offset += 8 + chunk_len
    if not chunks or chunks[0][0] != b"JSON":
        raise CorruptAssetError(f"{name}: GLB has no JSON chunk first")
    try:
        doc = json.loads(chunks[0][1].decode("utf-8").rstrip(" \x00"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptAssetError(f"{name}: GLB JSON chunk does not parse: {exc}") from None
    bin_len = sum(len(c) for t, c in chunks if t == b"BIN\x00")
    for i, buf in enumerate(doc.get("buffers", []) or []):
        if "uri" not in buf and buf.get("byteLength", 0) > bin_len:
            raise CorruptAssetError(f"{name}: buffer {i} needs {buf['byteLength']} bytes, the BIN chunk has {bin_len}")
    _check_gltf_json(doc, path.parent, name)


def _check_gltf(path: Path) -> None:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptAssetError(f"{path.name}: glTF JSON does not parse: {exc}") from None
    _check_gltf_json(doc, path.parent, path.name)


def _resolve_map_path(rest: str, base: Path) -> Path | None:
    """The file of an MTL ``map_*`` statement (options may precede it; names may contain spaces)."""
    rest = rest.strip()
    candidates = [rest]
    tokens = rest.split()
    for i in range(len(tokens)):
        candidates.append(" ".join(tokens[i:]))
    for c in candidates:
        if c and (base / c).is_file():
            return base / c
    return None


def _obj_lines(path: Path) -> Iterator[str]:
    """The lines of an OBJ file, read as a stream (a large file is never held whole); binary data in its first
    4 KiB is refused before anything else is read."""
    with open(path, "rb") as f:
        if b"\x00" in f.read(4096):
            raise CorruptAssetError(f"{path.name}: binary data in a file named .obj (OBJ is a text format)")
        f.seek(0)
        for raw in f:
            try:
                yield raw.decode("utf-8")
            except UnicodeDecodeError:
                yield raw.decode("latin-1")


def _mtllib_lines(path: Path) -> Iterator[str]:
    """The ``mtllib`` statements of an OBJ file (left-stripped, line end removed)."""
    for line in _obj_lines(path):
        s = line.lstrip()
        if s.startswith("mtllib"):
            yield s.rstrip("\r\n")


def _mtl_maps(mtl: Path) -> Iterator[tuple[str, str, Path | None]]:
    """(statement, argument, resolved file or None) of every texture statement of an MTL file."""
    for line in mtl.read_text(errors="replace").splitlines():
        s = line.strip()
        statement = s.split(maxsplit=1)[0] if s else ""
        key = statement.lower()
        if key.startswith("map_") or key in ("bump", "disp", "decal", "norm"):
            rest = s.split(maxsplit=1)[1] if len(s.split(maxsplit=1)) > 1 else ""
            yield statement, rest, _resolve_map_path(rest, mtl.parent)


def _check_obj(path: Path) -> list[str]:
    has_v = has_f = False
    mtllibs = []
    for line in _obj_lines(path):
        s = line.lstrip()
        if s.startswith("v "):
            has_v = True
        elif s.startswith("f "):
            has_f = True
        elif s.startswith("mtllib"):
            mtllibs.append(s[len("mtllib"):].strip())
    if not has_v or not has_f:
        missing = " and ".join(w for w, ok in (("'v' (vertex)", has_v), ("'f' (face)", has_f)) if not ok)
        raise CorruptAssetError(f"{path.name}: not an OBJ mesh: no {missing} statements")
    warnings = []
    for lib in mtllibs:
        mtl = path.parent / lib
        if not mtl.is_file():
            # geometry-only exports often keep a dangling mtllib line; the mesh is still usable
            warnings.append(f"{MISSING_MATERIAL_LIBRARY} {lib!r} not found; loaded without materials")
            continue
        for statement, rest, found in _mtl_maps(mtl):
            if found is None:
                raise MissingResourceError(
                    f"{path.name}: texture {rest!r} referenced by {lib} ({statement}) not found")
    return warnings


def _check_ply(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(4)
    if not head.startswith(b"ply"):
        raise CorruptAssetError(f"{path.name}: not a PLY file (no 'ply' magic line)")


def _check_stl(path: Path) -> None:
    size = path.stat().st_size
    with open(path, "rb") as f:
        prefix = f.read(4096)
    head = prefix[:84]
    if head[:5].lower() == b"solid" and b"facet" in prefix:
        return  # ASCII STL
    if len(head) < 84:
        raise CorruptAssetError(f"{path.name}: {size} bytes is too short for a binary STL")
    (count,) = struct.unpack_from("<I", head, 80)
    expected = 84 + 50 * count
    if size < expected:
        raise CorruptAssetError(f"{path.name}: truncated binary STL: {count} triangles need {expected} bytes, file has {size}")


def _check_off(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(64).lstrip()
    if not (head.startswith(b"OFF") or head[1:4] == b"OFF" or head.startswith(b"COFF") or head.startswith(b"NOFF")):
        raise CorruptAssetError(f"{path.name}: not an OFF file (no 'OFF' header)")


_CHECKERS = {
    ".glb": _check_glb,
    ".gltf": _check_gltf,
    ".obj": _check_obj,
    ".ply": _check_ply,
    ".stl": _check_stl,
    ".off": _check_off,
}


def referenced_files(path: str | os.PathLike) -> list[Path]:
    """The existing files an asset file references, in reference order without repeats: glTF/GLB
    buffers and images with external URIs, an OBJ's material libraries and their texture maps.

    Missing references are left out (:func:`inspect_asset_file` reports them); a container too malformed
    to list its references gives ``[]`` (the check reports that as well). Raises ``OSError`` when the
    asset or a material library cannot be read."""
    p = Path(path)
    ext = p.suffix.lower()
    found: list[Path] = []
    if ext in (".gltf", ".glb"):
        doc = read_gltf_json(p)
        if doc is not None:
            found = [p.parent / unquote(uri) for _, _, uri in _gltf_uris(doc)]
    elif ext == ".obj":
        try:
            lines = list(_mtllib_lines(p))
        except CorruptAssetError:
            return []
        for s in lines:
            if s.startswith("mtllib"):
                mtl = p.parent / s[len("mtllib"):].strip()
                if mtl.is_file():
                    found.append(mtl)
                    found += [f for _, _, f in _mtl_maps(mtl) if f is not None]
    unique: list[Path] = []
    for f in found:
        if f.is_file() and f not in unique:
            unique.append(f)
    return unique


def inspect_asset_file(path: str | os.PathLike) -> list[str]:
    """Raise a :class:`~trellis2.ovoxel.errors.AssetLoadError` subclass naming the problem; else return a
    list of warnings about things that do not stop the asset from being used (e.g. a dangling OBJ ``mtllib``)."""
    p = check_asset_file(path)
    return list(_CHECKERS[p.suffix.lower()](p) or [])


def check_voxel_count(num_voxels: int, resolution: int, name: str = "mesh") -> None:
    """Raise :class:`EmptyOVoxelError` when a conversion gave no voxels: an empty O-Voxel is no
    training sample and no usable ``.ovx`` file."""
    if num_voxels == 0:
        raise EmptyOVoxelError(f"{name}: no voxels at resolution {resolution} (degenerate or zero-area geometry)")
