import collections
import tarfile

import pytest
from torch.utils.data import DataLoader

from _toy_shards import toy_collate, toy_decode, toy_stream, write_toy_dataset
from trellis2.data.shards import list_shards
from trellis2.data.stream import EpochLoader, ShardSource, ShardStream, assign_shards, pack_batches


def test_pack_batches_respects_budget_and_order():
    sizes = [30, 50, 40, 90, 150, 10, 10, 10]
    batches = pack_batches(sizes, max_voxels=100, max_batch_size=2)
    assert [i for b in batches for i in b] == list(range(len(sizes)))
    for b in batches:
        assert len(b) <= 2
        assert len(b) == 1 or sum(sizes[i] for i in b) <= 100
    assert [4] in batches  # oversize item alone


def test_assign_shards_partitions_and_never_leaves_a_slot_empty():
    shards = [f"s{i}" for i in range(7)]
    parts = [assign_shards(shards, slot, 3) for slot in range(3)]
    assert sorted(s for p in parts for s in p) == shards
    few = [assign_shards(shards[:2], slot, 5) for slot in range(5)]
    assert all(len(p) == 1 for p in few)
    assert few[0] == ["s0"] and few[1] == ["s1"]


def _collect(stream, num_workers):
    loader = DataLoader(stream, batch_size=None, num_workers=num_workers)
    return list(loader)


@pytest.mark.parametrize("num_workers", [0, 2])
def test_eval_every_sample_once_and_equal_counts_across_ranks(tmp_path, num_workers):
    rows = write_toy_dataset(tmp_path, num_samples=23, samples_per_shard=4, split="val")  # 6 uneven shards
    shards = list_shards(tmp_path, "val")
    world = 4
    seen, counts = collections.Counter(), []
    for rank in range(world):
        stream = toy_stream(tmp_path, rows, shards, mode="eval", num_workers=num_workers, rank=rank,
                            world_size=world)
        batches = _collect(stream, num_workers)
        counts.append(len(batches))
        assert len(batches) == len(stream)
        for b in batches:
            assert b["num_voxels"] <= 100 or len(b["keys"]) == 1
            if not b["is_padding"]:
                seen.update(b["keys"])
    assert len(set(counts)) == 1, counts
    assert sorted(seen) == sorted(r["key"] for r in rows)
    assert set(seen.values()) == {1}


def test_eval_is_deterministic(tmp_path):
    rows = write_toy_dataset(tmp_path, num_samples=12, samples_per_shard=5, split="val")
    shards = list_shards(tmp_path, "val")
    a = [b["keys"] for b in _collect(toy_stream(tmp_path, rows, shards, mode="eval"), 0)]
    b = [b["keys"] for b in _collect(toy_stream(tmp_path, rows, shards, mode="eval"), 0)]
    assert a == b


def test_train_counts_follow_plan_and_epochs_shuffle(tmp_path):
    rows = write_toy_dataset(tmp_path, num_samples=40, samples_per_shard=6)
    shards = list_shards(tmp_path, "train")
    stream = toy_stream(tmp_path, rows, shards, mode="train", num_workers=2, world_size=1, shuffle_buffer=8,
                        max_batch_size=4)
    loader = EpochLoader(stream, batch_size=None, num_workers=2)
    e0 = [b["keys"] for b in loader]
    e1 = [b["keys"] for b in loader]
    assert len(e0) == len(e1) == len(stream) >= 10
    assert e0 != e1
    again = EpochLoader(toy_stream(tmp_path, rows, shards, mode="train", num_workers=2, shuffle_buffer=8,
                                   max_batch_size=4), batch_size=None, num_workers=2)
    assert [b["keys"] for b in again] == e0  # same seed and epoch: same order (resume)
    covered = {k for ks in e0 for k in ks}
    assert len(covered) > 0.6 * len(rows)


def test_a_state_saved_after_the_last_batch_resumes_with_the_next_epoch(tmp_path):
    """Lightning resumes a checkpoint saved on an epoch's last batch with the next epoch; the loader's first
    pass (asked for while the trainer's epoch is still the saved one) must be that epoch, whole."""
    rows = write_toy_dataset(tmp_path, num_samples=24, samples_per_shard=6)
    shards = list_shards(tmp_path, "train")

    def loader(epoch_fn=None):
        return EpochLoader(toy_stream(tmp_path, rows, shards, mode="train", shuffle_buffer=8, max_batch_size=4),
                           batch_size=None, num_workers=0, epoch_fn=epoch_fn)

    reference = loader()
    e0, e1 = [b["keys"] for b in reference], [b["keys"] for b in reference]
    assert e0 != e1 and len(e0) >= 3
    resumed = loader(epoch_fn=lambda: 0)
    resumed.load_state_dict({"epoch": 0, "batches": len(e0)})
    assert [b["keys"] for b in resumed] == e1
    assert resumed.state_dict() == {"epoch": 1, "batches": len(e1)}
    mid = loader(epoch_fn=lambda: 0)  # mid-epoch: the rest of the same epoch
    mid.load_state_dict({"epoch": 0, "batches": 2})
    assert [b["keys"] for b in mid] == e0[2:]
    assert mid.state_dict() == {"epoch": 0, "batches": len(e0)}


def test_stream_rejects_mismatched_worker_count(tmp_path):
    rows = write_toy_dataset(tmp_path, num_samples=4, samples_per_shard=2)
    stream = toy_stream(tmp_path, rows, list_shards(tmp_path, "train"), mode="train", num_workers=0)
    with pytest.raises(ValueError, match="planned for 0 workers"):
        EpochLoader(stream, batch_size=None, num_workers=2)  # caught before any worker starts


def _corrupt_member(shard, key, field):
    """Rewrite a shard with one member's bytes replaced by garbage of the same length."""
    with tarfile.open(shard) as t:
        members = [(m, t.extractfile(m).read()) for m in t.getmembers()]
    with tarfile.open(shard, "w") as t:
        for m, data in members:
            if m.name == f"{key}.{field}":
                data = b"\x93NUMPY garbage" + b"\xff" * (len(data) - 14)
            import io

            t.addfile(m, io.BytesIO(data))


def test_corrupt_member_is_skipped_and_counted(tmp_path):
    rows = write_toy_dataset(tmp_path, num_samples=10, samples_per_shard=5, split="val")
    shards = list_shards(tmp_path, "val")
    _corrupt_member(shards[1], rows[7]["key"], "coords.npy")
    batches = _collect(toy_stream(tmp_path, rows, shards, mode="eval"), 0)
    keys = [k for b in batches if not b["is_padding"] for k in b["keys"]]
    assert rows[7]["key"] not in keys and len(keys) == 9
    assert sum(b["num_skipped"] for b in batches) == 1
    assert sum(b["num_shard_errors"] for b in batches) == 0


def test_truncated_shard_counts_a_shard_error_and_goes_on(tmp_path):
    rows = write_toy_dataset(tmp_path, num_samples=10, samples_per_shard=5, split="val")
    shards = list_shards(tmp_path, "val")
    data = shards[0].read_bytes()
    shards[0].write_bytes(data[: len(data) // 2 + 100])
    batches = _collect(toy_stream(tmp_path, rows, shards, mode="eval"), 0)
    keys = [k for b in batches if not b["is_padding"] for k in b["keys"]]
    assert {r["key"] for r in rows[5:]} <= set(keys)  # the intact shard is read in full
    assert sum(b["num_shard_errors"] for b in batches) >= 1


def test_mixing_follows_weights(tmp_path):
    a_dir, b_dir = tmp_path / "a", tmp_path / "b"
    rows_a = write_toy_dataset(a_dir, 30, 10, prefix="a", sizes=[10] * 30)
    rows_b = write_toy_dataset(b_dir, 30, 10, prefix="b", sizes=[10] * 30)
    sources = [ShardSource("a", [str(s) for s in list_shards(a_dir, "train")], rows_a, weight=3.0),
               ShardSource("b", [str(s) for s in list_shards(b_dir, "train")], rows_b, weight=1.0)]
    stream = ShardStream(sources, decode=toy_decode, size=lambda s: len(s["coords"]), collate=toy_collate,
                         size_from_row=lambda r: r["num_voxels"], max_voxels=10, mode="train",
                         batches_per_rank=2000)
    keys = [k for b in DataLoader(stream, batch_size=None) for k in b["keys"]]
    frac_a = sum(k.startswith("a") for k in keys) / len(keys)
    assert 0.71 < frac_a < 0.79, frac_a


def test_keep_filter_drops_samples_by_meta(tmp_path):
    rows = write_toy_dataset(tmp_path, 20, 5, split="val")
    keep = lambda meta: meta["num_voxels"] < 30  # noqa: E731
    kept_rows = [r for r in rows if keep(r)]
    stream = toy_stream(tmp_path, kept_rows, list_shards(tmp_path, "val"), mode="eval", keep=keep)
    keys = [k for b in _collect(stream, 0) if not b["is_padding"] for k in b["keys"]]
    assert sorted(keys) == sorted(r["key"] for r in kept_rows)


def test_train_stream_with_only_corrupt_samples_raises_instead_of_spinning(tmp_path):
    rows = write_toy_dataset(tmp_path, num_samples=3, samples_per_shard=3)
    shard = list_shards(tmp_path, "train")[0]
    for r in rows:
        _corrupt_member(shard, r["key"], "coords.npy")
    stream = toy_stream(tmp_path, rows, [shard], mode="train", batches_per_rank=5)
    with pytest.raises(RuntimeError, match="no readable sample"):
        _collect(stream, 0)


def test_train_batch_budget_larger_than_the_data_still_completes(tmp_path):
    rows = write_toy_dataset(tmp_path, num_samples=5, samples_per_shard=2)
    stream = toy_stream(tmp_path, rows, list_shards(tmp_path, "train"), mode="train", max_voxels=10**9,
                        num_workers=2)
    batches = _collect(stream, 2)
    assert len(batches) == len(stream) == 1
    for b in batches:
        assert len(b["keys"]) == len(set(b["keys"]))  # no sample twice in one batch


def test_a_sample_that_fails_is_decoded_and_logged_once_per_run(tmp_path, caplog):
    from _toy_shards import toy_row_size, toy_size

    rows = write_toy_dataset(tmp_path, num_samples=4, samples_per_shard=4, sizes=[10] * 4)
    shard = list_shards(tmp_path, "train")[0]
    _corrupt_member(shard, rows[2]["key"], "coords.npy")
    attempts = collections.Counter()

    def counting_decode(raw):
        attempts[raw["__key__"]] += 1
        return toy_decode(raw)

    stream = ShardStream([ShardSource("toy", [str(shard)], rows)], decode=counting_decode, size=toy_size,
                         collate=toy_collate, size_from_row=toy_row_size, max_voxels=10, mode="train",
                         batches_per_rank=30)  # ten passes over the 3 readable samples
    with caplog.at_level("WARNING", logger="trellis2.data.stream"):
        batches = _collect(stream, 0)
    assert len(batches) == 30 and rows[2]["key"] not in {k for b in batches for k in b["keys"]}
    assert attempts[rows[2]["key"]] == 1 and attempts[rows[0]["key"]] >= 9
    assert sum("skipping corrupt sample" in r.getMessage() for r in caplog.records) == 1
    assert sum(b["num_skipped"] for b in batches) >= 9  # still counted on every pass
