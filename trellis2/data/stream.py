"""Streaming shards into batches: shard assignment per rank and worker, skipping of corrupt samples,
voxel-budget batching, equal batch counts per rank, weighted mixing of datasets.

The stream of one DataLoader worker ("slot" ``rank * num_workers + worker``) is built from plain
generators, in this order::

    assigned shards --tar--> raw samples --filter(meta)--> shuffle buffer (raw bytes) --decode--> samples
        --mix datasets by weight--> voxel-budget batches --cut/pad to the planned count--> collate

Equal batch counts per rank, which DDP needs to never hang, come from a plan computed identically on every
rank from the manifest: in ``train`` mode every slot cycles its shards endlessly and stops after its planned
number of batches; in ``eval`` mode every slot reads its shards once, in order, and is padded (by repeating
its own batches, flagged ``is_padding``) up to the largest slot's count.

Corrupt samples (a member that does not decode) are skipped and counted; a shard whose tar structure is
broken is abandoned at the break and counted. Each batch carries the counts since the previous batch of
its worker, so the main process can sum them exactly (see ``OVoxelDataModule.skipped_samples``), and the
name of the dataset each sample came from (``datasets``).
"""

from __future__ import annotations

import json
import logging
import math
import random
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from torch.utils.data import DataLoader, IterableDataset, get_worker_info

__all__ = [
    "ShardSource",
    "SkipStats",
    "assign_shards",
    "iter_shard_samples",
    "pack_batches",
    "plan_eval_batches",
    "plan_train_batches",
    "ShardStream",
    "EpochLoader",
]

log = logging.getLogger(__name__)

_END_OF_PASS = object()  # marker between passes of an endless (train) shard stream


@dataclass
class ShardSource:
    """One dataset of a mixture: its shards, its weight, and the manifest rows that pass the filters."""

    name: str
    shards: list[str]
    rows: list[dict]  # manifest rows after filtering, in shard order
    weight: float = 1.0

    def __post_init__(self) -> None:
        if not self.shards:
            raise ValueError(f"dataset {self.name!r}: no shards")
        if not (self.weight > 0 and math.isfinite(self.weight)):
            raise ValueError(f"dataset {self.name!r}: weight must be positive and finite, got {self.weight}")


@dataclass
class SkipStats:
    """Counts of what a worker had to skip (reset after each batch it emits)."""

    samples: int = 0  # samples whose members failed to decode
    shard_errors: int = 0  # tar-level errors (truncated or broken archive): the rest of that shard is lost
    reasons: dict = field(default_factory=dict)

    def note(self, kind: str, reason: str) -> None:
        if kind == "sample":
            self.samples += 1
        else:
            self.shard_errors += 1
        self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def take(self) -> tuple[int, int]:
        out = (self.samples, self.shard_errors)
        self.samples = self.shard_errors = 0
        self.reasons = {}
        return out


def assign_shards(shards: Sequence[str], slot: int, num_slots: int) -> list[str]:
    """Shards of one (rank, worker) slot: every ``num_slots``-th shard starting at ``slot``.

    With fewer shards than slots, a slot without a share gets shard ``slot % len(shards)`` so that every
    stream is non-empty (train mode repeats data anyway; eval mode marks such a slot's batches as padding).
    """
    if not shards:
        raise ValueError("no shards to assign")
    if not 0 <= slot < num_slots:
        raise ValueError(f"slot {slot} out of range for {num_slots} slots")
    mine = list(shards[slot::num_slots])
    return mine if mine else [shards[slot % len(shards)]]


def owns_shards(num_shards: int, slot: int, num_slots: int) -> bool:
    return slot < num_shards


def iter_shard_samples(shards: Iterable[str], stats: SkipStats) -> Iterator[dict]:
    """Raw webdataset samples (``{"__key__", "__url__", field: bytes}``) from tar shards, in order.

    Tar-level errors are counted in ``stats`` and the stream goes on with the next shard.
    """
    from webdataset.tariterators import tarfile_samples

    def handler(exc: Exception) -> bool:
        reason = f"{type(exc).__name__}: {str(exc).split(' @ ')[0][:200]}"
        stats.note("shard", reason)
        log.warning("skipping the rest of a shard after a read error: %s", reason)
        return True  # continue with the next shard

    for shard in shards:
        yield from tarfile_samples([{"url": str(shard)}], handler=handler)


def pack_batches(sizes: Sequence[int], max_voxels: int, max_batch_size: int | None = None) -> list[list[int]]:
    """Greedy next-fit packing of items (in order) into batches of at most ``max_voxels`` voxels and at
    most ``max_batch_size`` items. An item larger than the budget gets a batch of its own."""
    batches: list[list[int]] = []
    cur: list[int] = []
    cur_voxels = 0
    for i, n in enumerate(sizes):
        if cur and (cur_voxels + n > max_voxels or (max_batch_size and len(cur) >= max_batch_size)):
            batches.append(cur)
            cur, cur_voxels = [], 0
        cur.append(i)
        cur_voxels += n
    if cur:
        batches.append(cur)
    return batches


def _rows_by_shard(rows: Iterable[Mapping]) -> dict[str, list[Mapping]]:
    out: dict[str, list[Mapping]] = {}
    for r in rows:
        out.setdefault(r["shard"], []).append(r)
    return out


def plan_eval_batches(sources: Sequence[ShardSource], size_fn: Callable[[Mapping], int], num_slots: int,
                      max_voxels: int, max_batch_size: int | None) -> list[int]:
    """Number of real batches each slot produces in eval mode (every sample once, in shard order)."""
    counts = []
    for slot in range(num_slots):
        n = 0
        for src in sources:
            if not owns_shards(len(src.shards), slot, num_slots):
                continue
            by_shard = _rows_by_shard(src.rows)
            sizes = [size_fn(r) for s in assign_shards(src.shards, slot, num_slots)
                     for r in by_shard.get(_shard_name(s), [])]
            n += len(pack_batches(sizes, max_voxels, max_batch_size))
        counts.append(n)
    return counts


def plan_train_batches(sources: Sequence[ShardSource], size_fn: Callable[[Mapping], int], world_size: int,
                       max_voxels: int, max_batch_size: int | None, seed: int = 0) -> int:
    """Batches per rank per epoch in train mode: one epoch ≈ one pass over all (filtered) samples, packed
    in a random order, divided evenly over the ranks (at least 1)."""
    sizes = [size_fn(r) for src in sources for r in src.rows]
    random.Random(seed).shuffle(sizes)
    total = len(pack_batches(sizes, max_voxels, max_batch_size))
    return max(1, math.ceil(total / world_size))


def _shard_name(path: str) -> str:
    return str(path).replace("\\", "/").rsplit("/", 1)[-1]


def _split_evenly(total: int, parts: int, index: int) -> int:
    return total // parts + (1 if index < total % parts else 0)


class ShardStream(IterableDataset):
    """An iterable dataset of collated batches over one or more :class:`ShardSource` s.

    ``decode(raw) -> sample`` turns a raw webdataset sample into a decoded one (raise to mark it
    corrupt), ``size(sample) -> int`` gives its voxel/token count, ``collate(list) -> batch`` makes a batch
    (a dict), ``keep(meta) -> bool`` filters on the sample's ``meta.json`` (the same predicate that
    selected the manifest rows, so plans and streams agree).

    ``mode="train"``: shuffled, endless per slot, cut at ``batches_per_rank``. ``mode="eval"``: every sample
    once in shard order, padded per slot to the largest slot's batch count. Set ``rank`` and
    ``world_size`` before making the DataLoader (the DataModule does, from the trainer).
    """

    def __init__(self, sources: Sequence[ShardSource], *, decode: Callable[[dict], Any],
                 size: Callable[[Any], int], collate: Callable[[list], dict],
                 keep: Callable[[Mapping], bool] | None = None, size_from_row: Callable[[Mapping], int],
                 max_voxels: int, max_batch_size: int | None = None, mode: str = "train",
                 shuffle_buffer: int = 16, seed: int = 0, batches_per_rank: int | None = None,
                 num_workers: int = 0, rank: int = 0, world_size: int = 1):
        if mode not in ("train", "eval"):
            raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
        if max_voxels <= 0:
            raise ValueError(f"max_voxels must be positive, got {max_voxels}")
        if not sources:
            raise ValueError("ShardStream needs at least one source")
        self.sources = list(sources)
        self.decode, self.size, self.collate, self.keep = decode, size, collate, keep
        self.size_from_row = size_from_row
        self.max_voxels, self.max_batch_size = int(max_voxels), max_batch_size
        self.mode, self.shuffle_buffer, self.seed = mode, int(shuffle_buffer), int(seed)
        self.num_workers = int(num_workers)
        self._batches_per_rank_override = batches_per_rank
        self.epoch = 0
        self._local_iters = 0
        self._start = 0
        self._current_epoch = 0
        self.set_distributed(rank, world_size)

    # -- planning ----------------------------------------------------------------------------------
    def set_distributed(self, rank: int, world_size: int) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} out of range for world size {world_size}")
        self.rank, self.world_size = int(rank), int(world_size)
        slots = self.world_size * max(1, self.num_workers)
        if self.mode == "eval":
            self.slot_counts = plan_eval_batches(self.sources, self.size_from_row, slots, self.max_voxels,
                                                 self.max_batch_size)
            self.batches_per_slot = max(max(self.slot_counts), 1)
            self.batches_per_rank = self.batches_per_slot * max(1, self.num_workers)
        else:
            self.slot_counts = None
            # an endless stream never fills a budget larger than the data: cap a train batch at the number
            # of samples its slot can see, so a batch never repeats a sample and always completes
            self.slot_sample_caps = []
            for slot in range(slots):
                n = 0
                for src in self.sources:
                    by_shard = _rows_by_shard(src.rows)
                    n += sum(len(by_shard.get(_shard_name(sh), [])) for sh in assign_shards(src.shards, slot, slots))
                self.slot_sample_caps.append(max(1, n))
            self.batches_per_rank = int(self._batches_per_rank_override or plan_train_batches(
                self.sources, self.size_from_row, self.world_size, self.max_voxels, self.max_batch_size,
                self.seed))

    def __len__(self) -> int:
        return self.batches_per_rank

    def __getstate__(self) -> dict:
        # workers need shards and callables, not the manifest rows or the planner (which may be a bound
        # method of a DataModule holding a trainer)
        state = self.__dict__.copy()
        state["sources"] = [ShardSource(s.name, s.shards, [], s.weight) for s in self.sources]
        state["size_from_row"] = None
        return state

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self._local_iters = int(epoch), 0

    def set_start(self, batches: int) -> None:
        """Make the next pass (train mode) skip the first ``batches`` batches of this rank's epoch: the
        resume position. With ``W`` workers the DataLoader takes batch ``i`` from worker ``i % W`` (each
        worker's count differs by at most one, the first ones having more), so worker ``w`` skips its
        share of them — the samples are still read (the packing depends on them) but not collated."""
        if not 0 <= batches <= self.batches_per_rank:
            raise ValueError(f"start {batches} outside this rank's {self.batches_per_rank} batches per epoch")
        self._start = int(batches)

    # -- iteration ---------------------------------------------------------------------------------
    def _worker(self) -> tuple[int, int]:
        info = get_worker_info()
        if info is None:
            return 0, 1
        if info.num_workers != max(1, self.num_workers):
            raise RuntimeError(f"ShardStream planned for {self.num_workers} workers but the DataLoader "
                               f"has {info.num_workers}; pass the same num_workers to both")
        return info.id, info.num_workers

    def _raw_samples(self, src: ShardSource, shards: list[str], stats: SkipStats, rng: random.Random,
                     endless: bool) -> Iterator[dict]:
        """Filtered raw samples of one source on this slot; train mode shuffles and cycles, yielding
        :data:`_END_OF_PASS` after each pass over the shards."""
        while True:
            order = list(shards)
            if endless:
                rng.shuffle(order)
            buffer: list[dict] = []
            for raw in iter_shard_samples(order, stats):
                if self.keep is not None:
                    try:
                        meta = json.loads(raw["meta.json"])
                    except Exception as exc:  # noqa: BLE001 - a broken meta member is a corrupt sample
                        stats.note("sample", f"meta.json: {type(exc).__name__}")
                        continue
                    if not self.keep(meta):
                        continue
                if endless and self.shuffle_buffer > 1:
                    buffer.append(raw)
                    if len(buffer) < self.shuffle_buffer:
                        continue
                    raw = buffer.pop(rng.randrange(len(buffer)))
                yield raw
            while buffer:
                yield buffer.pop(rng.randrange(len(buffer)))
            if not endless:
                return
            yield _END_OF_PASS

    def _decoded(self, raws: Iterator[dict], stats: SkipStats, name: str = "") -> Iterator[Any]:
        ok_this_pass = 0
        failed: dict[tuple, str] = {}  # (shard, key) → reason: a sample that failed once is not decoded again
        for raw in raws:
            if raw is _END_OF_PASS:
                if ok_this_pass == 0:  # cycling would spin forever without yielding
                    raise RuntimeError(f"dataset {name!r}: a full pass over this worker's shards gave no "
                                       f"readable sample (skips: {dict(stats.reasons)})")
                ok_this_pass = 0
                continue
            where = (raw.get("__url__"), raw.get("__key__"))
            if where in failed:  # counted again, logged once
                stats.note("sample", failed[where])
                continue
            raw["__epoch__"] = self._current_epoch  # a decoder's per-epoch randomness depends on it
            try:
                sample = self.decode(raw)
            except Exception as exc:  # noqa: BLE001 - any decode failure marks the sample corrupt
                reason = f"{type(exc).__name__}: {str(exc)[:200]}"
                failed[where] = reason
                stats.note("sample", reason)
                log.warning("skipping corrupt sample %s from %s for the rest of the run: %s", raw.get("__key__"),
                            raw.get("__url__"), reason)
                continue
            ok_this_pass += 1
            yield name, sample  # the dataset name travels with the sample into the batch

    def _mixed(self, streams: list[Iterator[Any]], weights: list[float], rng: random.Random) -> Iterator[Any]:
        streams, weights = list(streams), list(weights)
        while streams:
            i = rng.choices(range(len(streams)), weights=weights)[0] if len(streams) > 1 else 0
            try:
                yield next(streams[i])
            except StopIteration:
                del streams[i], weights[i]

    def _batches(self, samples: Iterator[Any], max_items: int | None = None) -> Iterator[list]:
        limit = min(x for x in (self.max_batch_size, max_items, float("inf")) if x)
        cur: list = []
        cur_voxels = 0
        for s in samples:
            n = self.size(s[1])
            if cur and (cur_voxels + n > self.max_voxels or len(cur) >= limit):
                yield cur
                cur, cur_voxels = [], 0
            cur.append(s)
            cur_voxels += n
        if cur:
            yield cur

    def __iter__(self) -> Iterator[dict]:
        # the start position is taken now: a DataLoader without workers calls iter() when its own
        # iterator is made, and the main process's copy must not skip again on the next pass
        start, self._start = self._start, 0
        return self._iterate(start)

    def _iterate(self, start: int) -> Iterator[dict]:
        worker, num_workers = self._worker()
        epoch = self.epoch + self._local_iters
        self._local_iters += 1
        self._current_epoch = epoch
        slot = self.rank * num_workers + worker
        num_slots = self.world_size * num_workers
        stats = SkipStats()
        rng = random.Random(f"{self.seed}/{epoch}/{slot}")
        train = self.mode == "train"

        streams, weights = [], []
        for src in self.sources:
            if not train and not owns_shards(len(src.shards), slot, num_slots):
                continue
            shards = assign_shards(src.shards, slot, num_slots)
            streams.append(self._decoded(self._raw_samples(src, shards, stats, rng, endless=train), stats, src.name))
            weights.append(src.weight)
        if train:
            target = _split_evenly(self.batches_per_rank, num_workers, worker)
            skip = _split_evenly(start, num_workers, worker)
            cap = self.slot_sample_caps[slot] if slot < len(self.slot_sample_caps) else None
            for i, group in enumerate(self._batches(self._mixed(streams, weights, rng), cap)):
                if i >= target:
                    break
                if i >= skip:
                    yield self._finish(group, stats, padding=False)
            return

        # eval: each source packed on its own, as planned; then padded up to the largest slot's count
        target = self.batches_per_slot
        planned = self.slot_counts[slot] if slot < len(self.slot_counts) else 0
        keep_for_padding = max(1, target - planned)  # keep only what padding can need, not the whole set
        filler: list[list] = []
        count = 0
        for group in (g for st in streams for g in self._batches(st)):
            if count >= target:
                log.warning("eval slot %d produced more batches than planned (%d); extra ones dropped",
                            slot, target)
                break
            if len(filler) < keep_for_padding:
                filler.append(group)
            count += 1
            yield self._finish(group, stats, padding=False)
        if count < target:
            if not filler:  # a slot without shards of its own pads with its fallback shard's first batch
                fallback = [self._decoded(self._raw_samples(src, assign_shards(src.shards, slot, num_slots),
                                                            stats, rng, endless=False), stats, src.name)
                            for src in self.sources]
                filler = [g for st in fallback for g in self._batches(st)][:1]
            if not filler:
                raise RuntimeError(f"eval slot {slot}: no readable sample to pad {target} batches with")
            for i in range(target - count):
                yield self._finish(filler[i % len(filler)], stats, padding=True)

    def _finish(self, group: list, stats: SkipStats, padding: bool) -> dict:
        batch = self.collate([sample for _, sample in group])
        batch["datasets"] = [name for name, _ in group]
        skipped, shard_errors = stats.take()
        batch["num_skipped"] = skipped
        batch["num_shard_errors"] = shard_errors
        batch["is_padding"] = padding
        return batch


class EpochLoader(DataLoader):
    """DataLoader that tells its :class:`ShardStream` the epoch before each pass, so that non-persistent
    workers (fresh dataset copies every epoch) still shuffle differently per epoch and deterministically
    on resume. ``epoch_fn()`` gives the epoch (e.g. the trainer's); without it passes are counted.
    ``finalize(batch)`` runs on each batch in the main process (e.g. to build objects that cannot be
    pickled across worker processes).

    Stateful: ``state_dict()`` is ``{"epoch", "batches"}``, the batches of the current pass consumed so
    far (counted in the main process, as they leave the iterator; Lightning does not prefetch from a
    sized loader). Lightning saves it in every checkpoint and hands it back on resume; the next pass of
    that epoch then continues with the following batch (:meth:`ShardStream.set_start`); a state saved after
    the epoch's last batch makes that pass the next epoch's, from its first batch."""

    def __init__(self, dataset: ShardStream, *args, epoch_fn: Callable[[], int | None] | None = None,
                 finalize: Callable[[Any], Any] | None = None, **kwargs):
        super().__init__(dataset, *args, **kwargs)
        if isinstance(dataset, ShardStream) and max(1, self.num_workers) != max(1, dataset.num_workers):
            raise ValueError(f"the ShardStream was planned for {dataset.num_workers} workers but the loader has "
                             f"{self.num_workers}; pass the same num_workers to both")
        self._epoch_fn = epoch_fn
        self._finalize = finalize
        self._passes = 0
        self._epoch = 0
        self._consumed = 0
        self._resume: dict[str, int] | None = None

    def __iter__(self):
        epoch = self._epoch_fn() if self._epoch_fn is not None else None
        epoch = self._passes if epoch is None else int(epoch)
        resume, self._resume = self._resume, None
        resumed = resume is not None and int(resume["epoch"]) == epoch and isinstance(self.dataset, ShardStream)
        start = min(int(resume["batches"]), len(self.dataset)) if resumed else 0
        if resumed and start == len(self.dataset):
            # saved after the epoch's last batch: Lightning goes on with the next epoch, and so does this pass
            # (asked for before Lightning moves its epoch on; an empty pass would cost an epoch number)
            epoch, start = epoch + 1, 0
        self.dataset.set_epoch(epoch)
        self._passes += 1
        self._epoch, self._consumed = epoch, start
        if resumed:
            self.dataset.set_start(start)
        it = super().__iter__()  # workers (if any) get their copy of the dataset, start included, now
        return _FinalizingIterator(it, self._finalize, self._count)

    def _count(self) -> None:
        self._consumed += 1

    def state_dict(self) -> dict[str, int]:
        return {"epoch": int(self._epoch), "batches": int(self._consumed)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if state:
            self._resume = {"epoch": int(state["epoch"]), "batches": int(state["batches"])}


class _FinalizingIterator:
    """Applies ``finalize`` (if any) to each batch of a DataLoader iterator and calls ``on_batch`` as each
    batch leaves it; other attributes pass through."""

    def __init__(self, inner, finalize, on_batch=None):
        self._inner, self._finalize, self._on_batch = inner, finalize, on_batch

    def __iter__(self):
        return self

    def __next__(self):
        batch = next(self._inner)
        if self._on_batch is not None:
            self._on_batch()
        return batch if self._finalize is None else self._finalize(batch)

    def __len__(self):
        return len(self._inner)

    def __getattr__(self, name):
        return getattr(self._inner, name)
