"""Raw 3D assets → webdataset shards of O-Voxels, materials, meshes and rendered prompt views.

    python -m trellis2.data.prepare inputs=[path/to/meshes] output=data/shards resolutions=[256] num_views=16
    python -m trellis2.data.prepare --config my_prepare.yaml workers=8

Inputs are folders (searched recursively for glb/gltf/obj/ply/stl/off), globs, single files, or CSV files
with a ``path`` column (relative to the CSV) and optional ``score`` (a user quality score kept in the
manifest) and ``split`` columns. Each asset becomes one sample keyed by the sha256 of its file and of
every file it references (:func:`trellis2.data.shards.asset_key`); identical assets are processed once.
Splits come from the key (``val_fraction``); a dataset of at least 2 samples keeps at least one
validation asset. Settings come from :class:`PrepareConfig` defaults, then ``--config`` YAML,
then ``key=value`` overrides; the resolved config is saved as ``prepare_config.yaml`` in the output.

The run is resumable: committed samples and recorded failures are skipped (``retry_failed=true`` retries
failures), and a run killed at any point is completed by running the same command again, with no
duplicates (see :mod:`trellis2.data.shards`). Ctrl-C (SIGINT) or SIGTERM stops it within the asset being
processed, commits the finished samples and exits with status 130. One bad asset never stops the run:
its stage (``hash`` for a file that cannot be read) and reason go to ``failures.jsonl``;
``summary.json`` has the counts and per-stage timings. An input that does not exist or an output folder that
cannot be written is one line and exit status 2, before anything is written; no input file at all (an empty
folder, or only unsupported files) is a warning and exit status 1.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import json
import logging
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES
from trellis2.cli import run_main
from .shards import (FailureLog, ShardWriter, asset_key, atomic_write_text, scan_shards, split_for_key, split_score,
                     write_manifest)

__all__ = ["PrepareConfig", "PrepareSetupError", "AssetTask", "discover_inputs", "prepare", "prepare_whole", "finished", "load_config", "main"]

log = logging.getLogger(__name__)


@dataclass
class PrepareConfig:
    """All settings of a ``prepare`` run (saved with the output for reproducibility)."""

    inputs: list = field(default_factory=list)  # folders, globs, files or CSV lists
    output: str = "data/shards"
    recursive: bool = True
    z_up: Any = "auto"  # load_asset's frame: auto = glTF Y-up turned Z-up, other formats as they are;
    # true turns every file (Blender's OBJ import does), false keeps file axes
    resolutions: list = field(default_factory=lambda: [256])
    boundary_weight: float = 0.2  # O-Voxel QEF weights used by the official toolkit
    regularization_weight: float = 1e-2
    material: bool = True  # voxelise PBR attributes where the asset has materials
    material_resolutions: Optional[list] = None  # default: all resolutions
    store_mesh: bool = True  # normalised mesh (+ UVs/textures) for render losses
    num_views: int = 16
    view_size: int = 512
    view_format: str = "webp"  # webp (lossless) or png, RGBA
    fov_deg: list = field(default_factory=lambda: [10.0, 70.0])
    max_faces: Optional[int] = None  # assets with more faces are recorded as failures (skipped)
    val_fraction: float = 0.01
    seed: int = 0  # camera / light sampling; per asset it is combined with the key
    workers: int = 1
    threads_per_worker: int = 1
    shard_max_bytes: int = 1 << 30
    shard_max_samples: int = 10_000
    retry_failed: bool = False
    progress: bool = True

    def validate(self) -> "PrepareConfig":
        if not self.inputs:
            raise ValueError("prepare: no inputs given (inputs=[folder, glob, file or csv, ...])")
        if isinstance(self.inputs, str):
            self.inputs = [self.inputs]
        self.resolutions = [int(r) for r in self.resolutions]
        if not self.resolutions or any(r < 2 or r & (r - 1) for r in self.resolutions):
            raise ValueError(f"resolutions must be powers of two >= 2, got {self.resolutions}")
        if self.material_resolutions is not None:
            self.material_resolutions = [int(r) for r in self.material_resolutions]
            extra = set(self.material_resolutions) - set(self.resolutions)
            if extra:
                raise ValueError(f"material_resolutions {sorted(extra)} are not among resolutions {self.resolutions}")
        if self.num_views < 0 or self.view_size < 8:
            raise ValueError(f"num_views must be >= 0 and view_size >= 8, got {self.num_views}, {self.view_size}")
        if self.view_format not in ("webp", "png"):
            raise ValueError(f"view_format must be 'webp' or 'png', got {self.view_format!r}")
        if len(self.fov_deg) != 2 or not 0 < self.fov_deg[0] <= self.fov_deg[1] < 180:
            raise ValueError(f"fov_deg must be [min, max] in (0, 180), got {self.fov_deg}")
        if not (isinstance(self.z_up, bool) or str(self.z_up).lower() in ("auto", "true", "false")):
            raise ValueError(f"z_up must be auto, true or false, got {self.z_up!r}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        return self


@dataclass
class AssetTask:
    """One asset to process: its file, key (sha256), split and optional user score."""

    path: str
    key: str
    split: str
    score: Optional[float] = None
    seed: int = 0


# --------------------------------------------------------------------------------------------------
# inputs


def _expand_folder(folder: Path, recursive: bool) -> list[Path]:
    """Asset files of a folder; a dangling link with an asset's name is kept (it becomes a failure with
    its reason instead of vanishing from the run)."""
    pattern = "**/*" if recursive else "*"
    return sorted(p for p in folder.glob(pattern)
                  if (p.is_file() or (p.is_symlink() and not p.exists())) and p.suffix.lower() in SUPPORTED_SUFFIXES)


def _read_csv(path: Path) -> list[dict]:
    rows = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "path" not in reader.fieldnames:
            raise ValueError(f"{path}: a CSV input needs a 'path' column, got columns {reader.fieldnames}")
        for r in reader:
            p = Path(r["path"])
            if not p.is_absolute():
                p = path.parent / p
            score = r.get("score")
            rows.append({"path": p, "score": float(score) if score not in (None, "") else None,
                         "split": (r.get("split") or None)})
    return rows


class PrepareSetupError(ValueError):
    """The inputs or the output folder cannot be used: reported in one line (exit status 2) before any work."""


def discover_inputs(inputs: Sequence[str], recursive: bool = True) -> list[dict]:
    """Expand folders, globs, files and CSV lists into ``[{path, score, split}]`` (sorted, de-duplicated
    by path; the first mention of a path wins)."""
    found: dict[str, dict] = {}

    def add(p: Path, score=None, split=None):
        found.setdefault(str(p.resolve()), {"path": p, "score": score, "split": split})

    for item in inputs:
        item = str(item)
        p = Path(item)
        if p.is_dir():
            for q in _expand_folder(p, recursive):
                add(q)
        elif p.is_file() and p.suffix.lower() == ".csv":
            for row in _read_csv(p):
                add(row["path"], row["score"], row["split"])
        elif p.is_file():
            add(p)
        elif any(ch in item for ch in "*?["):
            matches = sorted(Path(m) for m in glob.glob(item, recursive=True))
            if not matches:
                raise FileNotFoundError(f"input glob {item!r} matches no files")
            for q in matches:
                if q.is_file() and q.suffix.lower() in SUPPORTED_SUFFIXES:
                    add(q)
        else:
            raise FileNotFoundError(f"input {item!r} is not a folder, file, CSV or glob that exists")
    return sorted(found.values(), key=lambda r: str(r["path"]))


# --------------------------------------------------------------------------------------------------
# worker side


# a pool worker process builds its sample builder once, in its initialiser; the in-process mode
# (workers <= 1) passes its builder explicitly and leaves this unset
_WORKER_BUILDER: Optional[Callable[[AssetTask], tuple[dict, dict]]] = None


def _init_worker(config: dict, threads: int) -> None:
    """Initialiser of a pool worker process (never called in the caller's process)."""
    global _WORKER_BUILDER
    os.environ["OMP_NUM_THREADS"] = str(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and shuts the pool down
    import torch

    from .stages import OVoxelSampleBuilder  # not at the top: see _results

    torch.set_num_threads(threads)
    _WORKER_BUILDER = OVoxelSampleBuilder(PrepareConfig(**config))


def _run_task(task: AssetTask, builder: Optional[Callable[[AssetTask], tuple[dict, dict]]] = None) -> dict:
    """Process one asset; never raises an ``Exception`` (failures come back as data). A
    ``KeyboardInterrupt`` propagates, so Ctrl-C stops an in-process run."""
    from .stages import StageFailure  # not at the top: see _results

    t0 = time.perf_counter()
    try:
        members, record = (builder or _WORKER_BUILDER)(task)
        return {"ok": True, "task": task, "members": members, "record": record}
    except StageFailure as exc:
        return {"ok": False, "task": task, "stage": exc.stage, "error_type": type(exc.error).__name__,
                "reason": str(exc.error) or repr(exc.error), "seconds": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - an unexpected error is still one asset's failure
        return {"ok": False, "task": task, "stage": "unknown", "error_type": type(exc).__name__,
                "reason": str(exc) or repr(exc), "seconds": time.perf_counter() - t0}


@contextlib.contextmanager
def _thread_limit(threads: int) -> Iterator[None]:
    """torch intra-op threads and ``OMP_NUM_THREADS`` set to ``threads`` for the block, then restored:
    an in-process run must not leave its worker setting in the caller (e.g. a trainer)."""
    import torch

    previous_threads = torch.get_num_threads()
    previous_env = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous_threads)
        if previous_env is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = previous_env


# --------------------------------------------------------------------------------------------------
# driver


def _key_or_error(path: Path) -> tuple[Optional[str], Optional[BaseException]]:
    try:
        return asset_key(path), None
    except Exception as exc:  # noqa: BLE001 - an unreadable asset is one asset's failure
        return None, exc


def _hash_all(paths: list[Path], progress: bool) -> list[tuple[Optional[str], Optional[BaseException]]]:
    """``(key, None)`` or ``(None, error)`` per path."""
    from tqdm.auto import tqdm

    with ThreadPoolExecutor(max_workers=4) as ex:  # hashing is I/O bound and releases the GIL
        return list(tqdm(ex.map(_key_or_error, paths), total=len(paths), desc="hashing", disable=not progress))


HASH_STAGE = "hash"  # failures of this stage have no key; they are re-examined by every run


def _results(cfg: PrepareConfig, tasks: list[AssetTask]) -> Iterator[dict]:
    """Results of the tasks, in process (``workers <= 1``: Ctrl-C interrupts the asset being processed,
    signal handlers are untouched and the thread setting is restored afterwards) or in a spawn pool."""
    if not tasks:
        return
    # the stages (torch, rendering) load only when there is an asset to process: a rerun with nothing
    # left to do stays a fraction of a second
    from .stages import OVoxelSampleBuilder

    config = asdict(cfg)
    if cfg.workers <= 1:
        with _thread_limit(cfg.threads_per_worker):
            builder = OVoxelSampleBuilder(PrepareConfig(**config))
            for t in tasks:
                yield _run_task(t, builder)
        return
    # spawn: workers must not inherit the parent's torch/OpenMP thread state
    ctx = mp.get_context("spawn")
    with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(config, cfg.threads_per_worker),
                  maxtasksperchild=200) as pool:
        yield from pool.imap_unordered(_run_task, tasks, chunksize=1)


def prepare(cfg: PrepareConfig) -> dict:
    """Run the pipeline; returns the summary (also written to ``summary.json``)."""
    from tqdm.auto import tqdm

    cfg.validate()
    t_start = time.perf_counter()
    out = Path(cfg.output)
    try:  # the inputs before the output folder: a mistyped input leaves nothing behind
        found = discover_inputs(cfg.inputs, cfg.recursive)
    except FileNotFoundError as exc:
        raise PrepareSetupError(str(exc)) from exc
    if not found:
        log.warning("no input file found in %s (supported: %s)", list(cfg.inputs), ", ".join(SUPPORTED_SUFFIXES))
    from omegaconf import OmegaConf

    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "prepare_config.yaml", OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    except OSError as exc:
        raise PrepareSetupError(f"output {out}: cannot be written ({exc.strerror or exc})") from exc
    keys = _hash_all([r["path"] for r in found], cfg.progress)
    scan = scan_shards(out)
    if scan.removed:
        log.warning("removed leftovers of an interrupted run: %s", ", ".join(scan.removed))
    failures = FailureLog(out / "failures.jsonl")
    failed = failures.load()
    if cfg.retry_failed and failed:
        failed = {}
        failures.rewrite([])
    stale = [k for k, r in failed.items() if r.get("stage") == HASH_STAGE]
    if stale:  # files that could not be read last time are hashed again now
        failed = {k: r for k, r in failed.items() if r.get("stage") != HASH_STAGE}
        failures.rewrite(failed.values())

    tasks, seen, duplicates = [], {}, []
    skipped_done = skipped_failed = n_fail = 0
    hashed_split: set[int] = set()   # indices of tasks whose split came from the key
    for row, (key, error) in zip(found, keys):
        if error is not None:
            failures.append({"key": None, "source": str(row["path"]), "stage": HASH_STAGE,
                             "error_type": type(error).__name__, "reason": str(error) or repr(error)})
            log.warning("failed %s at %s: %s: %s", row["path"], HASH_STAGE, type(error).__name__, error)
            n_fail += 1
            continue
        if key in seen:
            duplicates.append({"path": str(row["path"]), "same_as": seen[key]})
            continue
        seen[key] = str(row["path"])
        if key in scan.records:
            skipped_done += 1
            continue
        if key in failed:
            skipped_failed += 1
            continue
        if not row["split"]:
            hashed_split.add(len(tasks))
        split = row["split"] or split_for_key(key, cfg.val_fraction)
        tasks.append(AssetTask(str(row["path"]), key, split, row["score"], cfg.seed))
    val_candidates = _validation_candidates(cfg, tasks, hashed_split,
                                            [scan.records[k] for k in seen if k in scan.records])

    # SIGTERM (a scheduler's stop) commits the shards written so far, like Ctrl-C (SIGKILL is covered by
    # the resume scan). Either signal arriving while a shard or the failures file is being written is
    # deferred to the end of that write, so an interrupt never leaves a half-written shard; the caller's
    # handlers are restored afterwards
    interrupts = _Interrupts()
    previous_handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous_handlers[sig] = signal.signal(sig, interrupts.handler)
    writers: dict[str, ShardWriter] = {}
    stage_seconds: dict[str, float] = {}
    n_ok = 0
    interrupted = False
    bar = tqdm(total=len(tasks), desc="prepare", disable=not cfg.progress)

    def consume(batch: list[AssetTask]) -> int:
        """Process ``batch``, writing samples and failures; returns the number of samples written."""
        nonlocal n_ok, n_fail
        ok_before = n_ok
        results = _results(cfg, batch)
        try:
            for res in results:
                task = res["task"]
                if res["ok"]:
                    w = writers.get(task.split)
                    if w is None:
                        w = writers[task.split] = ShardWriter(
                            out, task.split, start_index=scan.next_index.get(task.split, 0),
                            max_bytes=cfg.shard_max_bytes, max_samples=cfg.shard_max_samples)
                    with interrupts.deferred():
                        w.write(task.key, res["members"], res["record"])
                    for stage, sec in res["record"].get("timings", {}).items():
                        stage_seconds[stage] = stage_seconds.get(stage, 0.0) + sec
                    n_ok += 1
                else:
                    with interrupts.deferred():
                        failures.append({"key": task.key, "source": task.path, "stage": res["stage"],
                                         "error_type": res["error_type"], "reason": res["reason"]})
                    log.warning("failed %s at %s: %s: %s", task.path, res["stage"], res["error_type"], res["reason"])
                    n_fail += 1
                bar.update(1)
                bar.set_postfix(ok=n_ok, failed=n_fail)
        finally:
            results.close()  # restores the thread setting / shuts the pool down now, not at garbage collection
        return n_ok - ok_before

    try:
        pending = list(tasks)
        # a small dataset's validation asset: candidates in split-score order until one is written
        for cand in val_candidates:
            pending.remove(cand)
            cand.split = "val"
            if consume([cand]):
                log.warning("val_fraction=%s puts none of the assets in 'val'; keeping one validation asset: %s",
                            cfg.val_fraction, cand.path)
                break
        consume(pending)
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: committing the shards written so far; rerun to continue")
    finally:
        bar.close()
        with interrupts.deferred(reraise=False):  # a second Ctrl-C does not abort the final commit
            for w in writers.values():
                w.close()
        for sig, previous in previous_handlers.items():
            signal.signal(sig, previous)
        interrupted = interrupted or interrupts.pending is not None

    final = scan_shards(out)
    rows = write_manifest(out, final.records.values())
    all_failures = failures.load()
    splits_done = {r["split"] for r in rows}
    if cfg.val_fraction > 0 and len(rows) >= 2 and "val" not in splits_done and not interrupted:
        log.warning("NO VALIDATION SPLIT: %d samples, none in 'val' (val_fraction=%s); give splits in a CSV "
                    "input or raise val_fraction", len(rows), cfg.val_fraction)
    summary = {
        "inputs": len(found),
        "duplicates": duplicates,
        "processed": n_ok,
        "failed": n_fail,
        "skipped_done": skipped_done,
        "skipped_failed": skipped_failed,
        "interrupted": interrupted,
        "total_samples": len(rows),
        "total_failures": len(all_failures),
        "samples_per_split": {s: sum(r["split"] == s for r in rows) for s in sorted({r["split"] for r in rows})},
        "shards": sorted({r["shard"] for r in rows}),
        "stage_seconds": stage_seconds,
        "stage_seconds_per_asset": {k: v / max(n_ok, 1) for k, v in stage_seconds.items()},
        "wall_seconds": time.perf_counter() - t_start,
        "workers": cfg.workers,
        "failures_by_stage": _count_by(all_failures.values(), "stage"),
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def prepare_whole(cfg: PrepareConfig) -> dict:
    """:func:`prepare` for a caller that goes on to use the dataset (synthetic data made on first use): Ctrl-C
    during the run is raised again as ``KeyboardInterrupt`` once the finished samples are committed (the next
    call continues), and a run that produced no sample raises ``RuntimeError``."""
    summary = prepare(cfg)
    if summary["interrupted"]:
        raise KeyboardInterrupt(f"data preparation in {cfg.output} interrupted; the next run continues it")
    if summary["total_samples"] == 0:
        raise RuntimeError(f"data preparation produced no samples; see {Path(cfg.output) / 'failures.jsonl'}")
    return summary


def finished(output: str | Path) -> bool:
    """Whether ``output`` holds a dataset whose last :func:`prepare` ran to the end: a manifest, and a
    ``summary.json`` that does not say ``interrupted`` (an interrupted or killed run is continued by the
    next :func:`prepare` into the same folder)."""
    out = Path(output)
    if not ((out / "manifest.parquet").is_file() or (out / "manifest.json").is_file()):
        return False
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return summary.get("interrupted") is False


def _validation_candidates(cfg: PrepareConfig, tasks: list[AssetTask], hashed_split: set[int],
                           committed: list[dict]) -> list[AssetTask]:
    """With ``val_fraction > 0`` and at least 2 samples, a dataset where the per-key rule put nothing in
    ``val`` (e.g. 15 assets at the default 0.01) keeps one validation asset: the pending assets whose
    split was not given by a CSV, smallest :func:`split_score` first; the first of them that is written
    becomes the validation sample (one that fails gives way to the next). Empty when none is needed."""
    if cfg.val_fraction <= 0 or len(tasks) + len(committed) < 2:
        return []
    if any(t.split == "val" for t in tasks) or any(r.get("split") == "val" for r in committed):
        return []
    candidates = sorted((tasks[i] for i in hashed_split), key=lambda t: split_score(t.key))
    if not candidates:
        log.warning("NO VALIDATION SPLIT: no pending asset can be moved to 'val' (splits given by the input "
                    "CSV, or every sample already committed as 'train')")
    return candidates


class _Interrupts:
    """SIGINT/SIGTERM handler of a run: raises ``KeyboardInterrupt``, except inside :meth:`deferred`
    blocks (shard and failure-log writes), where the signal is remembered and raised at the block's end."""

    def __init__(self) -> None:
        self.depth = 0
        self.pending: Optional[int] = None

    def handler(self, signum, frame) -> None:
        if self.depth:
            self.pending = signum
            return
        raise KeyboardInterrupt(f"signal {signum}")

    @contextlib.contextmanager
    def deferred(self, reraise: bool = True) -> Iterator[None]:
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
        if reraise and not self.depth and self.pending is not None:
            signum, self.pending = self.pending, None
            raise KeyboardInterrupt(f"signal {signum}")


def _count_by(rows, field_name: str) -> dict:
    out: dict = {}
    for r in rows:
        out[r.get(field_name)] = out.get(r.get(field_name), 0) + 1
    return out


def load_config(argv: Sequence[str]) -> PrepareConfig:
    """Defaults ← ``--config file.yaml`` ← ``key=value`` overrides (OmegaConf dot-list syntax)."""
    from omegaconf import OmegaConf

    argv = list(argv)
    base = OmegaConf.structured(PrepareConfig)
    if "--config" in argv:
        i = argv.index("--config")
        if i + 1 >= len(argv):
            raise ValueError("--config needs a file path")
        base = OmegaConf.merge(base, OmegaConf.load(argv[i + 1]))
        del argv[i: i + 2]
    bad = [a for a in argv if "=" not in a]
    if bad:
        raise ValueError(f"arguments must be key=value overrides, got {bad}; keys: {sorted(asdict(PrepareConfig()))}")
    merged = OmegaConf.merge(base, OmegaConf.from_dotlist(argv))
    return PrepareConfig(**OmegaConf.to_container(merged, resolve=True)).validate()


def _print_summary(summary: dict, out: str) -> None:
    print(f"prepared {summary['processed']} new samples ({summary['total_samples']} total in "
          f"{len(summary['shards'])} shards), {summary['failed']} new failures "
          f"({summary['total_failures']} total), skipped {summary['skipped_done']} done and "
          f"{summary['skipped_failed']} failed assets, {summary['wall_seconds']:.1f} s")
    if summary["stage_seconds_per_asset"]:
        print("seconds per asset: " + ", ".join(f"{k} {v:.3f}" for k, v in summary["stage_seconds_per_asset"].items()))
    if summary["total_failures"]:
        print(f"failures by stage: {summary['failures_by_stage']} (see {Path(out) / 'failures.jsonl'})")


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    try:
        cfg = load_config(argv)
    except Exception as exc:  # noqa: BLE001 - bad configuration is a user error, not a traceback
        print(f"prepare: bad configuration: {exc}", file=sys.stderr)
        return 2
    try:
        summary = prepare(cfg)
    except PrepareSetupError as exc:
        print(f"prepare: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before any asset was processed (discovery, hashing): nothing to commit
        print("prepare: interrupted before processing started; rerun to continue", file=sys.stderr)
        return 130
    _print_summary(summary, cfg.output)
    if summary["interrupted"]:
        return 130
    if summary["inputs"] == 0:  # nothing to do is not success (a wrong folder, only unsupported files): warned
        return 1
    return 0


if __name__ == "__main__":
    run_main(main)
