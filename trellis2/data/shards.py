"""Webdataset shards: writing with bounded size and crash-safe commits, resume scanning, manifests.

Layout of a prepared dataset folder::

    {split}-{000000..}.tar          webdataset shards; member names are ``{key}.{field}``
    {split}-{000000..}.index.json   commit record of one shard: its samples and their manifest rows
    manifest.parquet, manifest.json one row per sample (all shards), for filtering and epoch lengths
    failures.jsonl                  one JSON line per asset that could not be processed, with the reason
    summary.json                    counts and timings of the last run

A shard is written to ``*.tar.partial`` and renamed when full; its index file is written (atomically)
after the rename, so a shard counts as done only once its index exists. A run killed at any point leaves
at most one partial shard per split (and possibly a renamed tar without index); :func:`scan_shards`
removes both and reports the samples of every committed shard, so a rerun redoes exactly the samples
that were not committed: no duplicates, nothing lost.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

from .checks import referenced_files

__all__ = [
    "KEY_PATTERN",
    "SHARD_PATTERN",
    "sha256_file",
    "asset_key",
    "split_score",
    "split_for_key",
    "ShardWriter",
    "ShardScan",
    "scan_shards",
    "list_shards",
    "FailureLog",
    "write_manifest",
    "read_manifest",
    "atomic_write_text",
]

KEY_PATTERN = re.compile(r"^[A-Za-z0-9_\-]+$")
FIELD_PATTERN = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*$")
SHARD_PATTERN = re.compile(r"^(?P<split>[A-Za-z0-9_]+)-(?P<index>\d{6})\.tar$")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes: the sample key (64 hex characters, no dots)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def asset_key(path: str | os.PathLike) -> str:
    """The sample key of an asset: the sha256 of its file, combined with the name and sha256 of every
    file it references (a ``.gltf``'s buffers and images, an OBJ's MTL and textures; see
    :func:`trellis2.data.checks.referenced_files`), so assets that share a file but not their resources
    are different samples. A file without references keeps its plain file hash."""
    path = Path(path)
    refs = referenced_files(path)
    main = sha256_file(path)
    if not refs:
        return main
    h = hashlib.sha256(("asset:" + main).encode())
    for ref in refs:
        rel = os.path.relpath(ref, path.parent).replace(os.sep, "/")
        h.update(f"\0{rel}\0{sha256_file(ref)}".encode())
    return h.hexdigest()


def split_score(key: str) -> float:
    """The key's uniform number in [0, 1) behind :func:`split_for_key` (smallest = first to be val)."""
    digest = hashlib.sha256(("split:" + key).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_for_key(key: str, val_fraction: float) -> str:
    """Stable train/val assignment from the key alone (independent of run order and of other assets)."""
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    return "val" if split_score(key) < val_fraction else "train"


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _shard_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}.tar"


def _index_path(tar_path: Path) -> Path:
    return tar_path.with_name(tar_path.name[: -len(".tar")] + ".index.json")


class ShardWriter:
    """Write samples of one split into ``{split}-{index:06d}.tar`` shards of bounded size.

    ``write(key, members, record)`` adds one sample: ``members`` maps field names (``"meta.json"``,
    ``"ovoxel_256.ovx"`` ...) to bytes, ``record`` is its manifest row. A new shard starts when the next
    sample would push the current one over ``max_bytes`` or ``max_samples`` (a single sample larger than
    ``max_bytes`` gets a shard of its own). Call :meth:`close` (or use it as a context manager) to
    commit the last shard.
    """

    def __init__(self, out_dir: str | os.PathLike, split: str, *, start_index: int = 0,
                 max_bytes: int = 1 << 30, max_samples: int = 10_000):
        if not re.fullmatch(r"[A-Za-z0-9_]+", split):
            raise ValueError(f"split name must be alphanumeric/underscore, got {split!r}")
        if max_bytes <= 0 or max_samples <= 0:
            raise ValueError(f"max_bytes and max_samples must be positive, got {max_bytes}, {max_samples}")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.split = split
        self.next_index = int(start_index)
        self.max_bytes = int(max_bytes)
        self.max_samples = int(max_samples)
        self.committed: list[Path] = []
        self._tar: tarfile.TarFile | None = None
        self._file = None
        self._path: Path | None = None
        self._records: list[dict] = []
        self._bytes = 0

    # -- public ------------------------------------------------------------------------------------
    def write(self, key: str, members: Mapping[str, bytes], record: Mapping | None = None) -> str:
        """Add a sample; returns the name of the shard it went into."""
        if not KEY_PATTERN.fullmatch(key):
            raise ValueError(f"sample key {key!r} must match {KEY_PATTERN.pattern} (no dots: webdataset "
                             "splits member names at the first dot)")
        if not members:
            raise ValueError(f"sample {key} has no members")
        size = 0
        for name, data in members.items():
            if not FIELD_PATTERN.fullmatch(name):
                raise ValueError(f"sample {key}: bad field name {name!r}")
            if not isinstance(data, (bytes, bytearray, memoryview)):
                raise TypeError(f"sample {key}: field {name!r} must be bytes, got {type(data).__name__}")
            size += 512 + ((len(data) + 511) // 512) * 512  # tar header + padded payload
        if self._tar is not None and (self._bytes + size > self.max_bytes
                                      or len(self._records) >= self.max_samples):
            self._commit()
        if self._tar is None:
            self._open()
        for name, data in members.items():
            info = tarfile.TarInfo(f"{key}.{name}")
            info.size = len(data)
            info.mode = 0o644
            info.mtime = 0  # deterministic archives
            self._tar.addfile(info, io.BytesIO(bytes(data)))
        row = dict(record or {})
        row["key"] = key
        row["split"] = self.split
        row["shard"] = self._path.name[: -len(".partial")]
        row["sample_bytes"] = size
        self._records.append(row)
        self._bytes += size
        return row["shard"]

    def close(self) -> None:
        if self._tar is not None:
            self._commit()

    def abandon(self) -> None:
        """Drop the open shard without committing it (what a crash leaves behind, minus the file)."""
        if self._tar is not None:
            self._tar.close()
            self._file.close()
            self._tar = self._file = None
            self._path.unlink(missing_ok=True)
            self._records, self._bytes = [], 0

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------------
    def _open(self) -> None:
        name = _shard_name(self.split, self.next_index)
        self.next_index += 1
        self._path = self.out_dir / (name + ".partial")
        self._file = open(self._path, "wb")
        self._tar = tarfile.open(fileobj=self._file, mode="w", format=tarfile.PAX_FORMAT)
        self._records, self._bytes = [], 0

    def _commit(self) -> None:
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        final = self._path.with_name(self._path.name[: -len(".partial")])
        os.replace(self._path, final)
        index = {"shard": final.name, "split": self.split, "num_samples": len(self._records),
                 "bytes": final.stat().st_size, "samples": self._records}
        atomic_write_text(_index_path(final), json.dumps(index))
        self.committed.append(final)
        self._tar = self._file = self._path = None
        self._records, self._bytes = [], 0


@dataclass
class ShardScan:
    """What a dataset folder holds: committed samples, the next free shard index per split, and the
    leftovers of an interrupted run that were removed."""

    records: dict[str, dict] = field(default_factory=dict)
    next_index: dict[str, int] = field(default_factory=dict)
    removed: list[str] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)

    @property
    def done_keys(self) -> set[str]:
        return set(self.records)


def scan_shards(out_dir: str | os.PathLike, clean: bool = True) -> ShardScan:
    """Read every shard's index; with ``clean``, delete partial shards and tars without an index.

    A tar whose index disagrees with it (size mismatch) is treated as uncommitted as well.
    """
    out = Path(out_dir)
    scan = ShardScan()
    if not out.is_dir():
        return scan
    for p in sorted(out.iterdir()):
        if p.name.endswith(".tar.partial") or p.name.endswith(".index.json.tmp"):
            scan.removed.append(p.name)
            if clean:
                p.unlink(missing_ok=True)
    for tar_path in sorted(out.glob("*.tar")):
        m = SHARD_PATTERN.match(tar_path.name)
        if not m:
            continue
        split, index = m.group("split"), int(m.group("index"))
        scan.next_index[split] = max(scan.next_index.get(split, 0), index + 1)
        idx_path = _index_path(tar_path)
        committed = False
        if idx_path.is_file():
            try:
                idx = json.loads(idx_path.read_text())
                committed = idx.get("bytes") == tar_path.stat().st_size
            except (OSError, json.JSONDecodeError):
                committed = False
        if not committed:
            scan.removed.append(tar_path.name)
            if clean:
                tar_path.unlink(missing_ok=True)
                idx_path.unlink(missing_ok=True)
            continue
        for row in idx["samples"]:
            if row["key"] in scan.records:
                scan.duplicates.append(row["key"])
            scan.records[row["key"]] = row
    return scan


def list_shards(data_dir: str | os.PathLike, split: str) -> list[Path]:
    """Committed shards of ``split`` in index order (a tar counts once its index file exists)."""
    out = Path(data_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {out}")
    shards = []
    for p in sorted(out.glob(f"{split}-*.tar")):
        if SHARD_PATTERN.match(p.name) and _index_path(p).is_file():
            shards.append(p)
    return shards


class FailureLog:
    """Append-only JSON-lines file of assets that failed, with the stage and the reason.

    Lines are flushed one by one; a torn last line from a killed run is ignored when reading.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def load(self) -> dict[str, dict]:
        out: dict[str, dict] = {}
        if not self.path.is_file():
            return out
        for line in self.path.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            out[row.get("key") or row.get("source", "")] = row
        return out

    def append(self, row: Mapping) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(json.dumps(dict(row)) + "\n")
            f.flush()

    def rewrite(self, rows: Iterable[Mapping]) -> None:
        atomic_write_text(self.path, "".join(json.dumps(dict(r)) + "\n" for r in rows))


def write_manifest(out_dir: str | os.PathLike, records: Iterable[Mapping]) -> list[dict]:
    """Write ``manifest.parquet`` and ``manifest.json`` (by split and shard, write order within a shard); returns the rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out_dir)
    rows = sorted((dict(r) for r in records), key=lambda r: (r["split"], r["shard"]))  # stable: write order within a shard
    columns: dict[str, list] = {}
    for r in rows:
        for k in r:
            columns.setdefault(k, [])
    flat = [{k: r.get(k) for k in columns} for r in rows]
    table = pa.Table.from_pylist(flat) if flat else pa.table({"key": pa.array([], pa.string())})
    tmp = out / "manifest.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out / "manifest.parquet")
    atomic_write_text(out / "manifest.json", json.dumps(flat, indent=0))
    return flat


def read_manifest(path: str | os.PathLike) -> list[dict]:
    """Rows of a manifest (``manifest.parquet`` preferred, else ``manifest.json``); ``path`` may be the
    dataset folder or the file itself. Without a manifest file, rows are read from the shard indexes."""
    p = Path(path)
    if p.is_dir():
        if (p / "manifest.parquet").is_file():
            p = p / "manifest.parquet"
        elif (p / "manifest.json").is_file():
            p = p / "manifest.json"
        else:
            scan = scan_shards(p, clean=False)
            if not scan.records:
                raise FileNotFoundError(f"no manifest and no committed shards in {path}")
            return list(scan.records.values())
    if p.suffix == ".parquet":
        import pyarrow.parquet as pq

        return pq.read_table(p).to_pylist()
    if p.suffix == ".json":
        return json.loads(p.read_text())
    raise ValueError(f"unknown manifest format: {p}")
