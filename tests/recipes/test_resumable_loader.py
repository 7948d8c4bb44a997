from __future__ import annotations

import pytest

from trellis2.recipes.synthetic_vectors import SyntheticVectors
from trellis2.recipes.resumable import EpochShardSampler, ResumableDataLoader


def _indices(batches):
    return [b["index"].tolist() for b in batches]


def _loader(dataset, num_workers=0, batch_size=4, rank=0, world=1):
    sampler = EpochShardSampler(len(dataset), rank=rank, world_size=world, seed=3)
    return ResumableDataLoader(dataset, sampler=sampler, batch_size=batch_size, num_workers=num_workers)


def test_shards_are_disjoint_equal_and_reshuffled_per_epoch():
    shards = [EpochShardSampler(103, rank=r, world_size=4, seed=1) for r in range(4)]
    epoch0 = [s.indices(0).tolist() for s in shards]
    assert {len(s) for s in epoch0} == {25}
    flat = sum(epoch0, [])
    assert len(set(flat)) == 100
    assert epoch0 != [s.indices(1).tolist() for s in shards]
    assert epoch0 == [EpochShardSampler(103, rank=r, world_size=4, seed=1).indices(0).tolist() for r in range(4)]


@pytest.mark.parametrize("num_workers", [0, 2])
@pytest.mark.parametrize("stop_after", [3, 10])  # mid-epoch, and exactly at the end of epoch 0
def test_resume_continues_the_same_order(num_workers, stop_after):
    dataset = SyntheticVectors(40, 3, 2, seed=0)
    reference = _loader(dataset)
    reference.sampler.set_epoch(0)
    order = _indices(list(reference))
    reference.sampler.set_epoch(1)
    order += _indices(list(reference))  # 2 epochs x 10 batches

    first = _loader(dataset, num_workers)
    first.sampler.set_epoch(0)
    consumed = []
    for batch in first:
        consumed.append(batch["index"].tolist())
        if len(consumed) == stop_after:
            break
    state = first.state_dict()
    assert state == {"epoch": 0, "batches": stop_after, "batch_size": 4}

    second = _loader(dataset, num_workers)
    second.load_state_dict(state)
    rest = _indices(list(second))  # the rest of the current epoch (or all of epoch 1)
    if stop_after < 10:
        second.sampler.set_epoch(1)
        rest += _indices(list(second))
    assert consumed + rest == order
    assert len(second) == 10


def test_batch_size_change_is_refused():
    dataset = SyntheticVectors(40, 3, 2, seed=0)
    with pytest.raises(ValueError, match="batch_size"):
        _loader(dataset, batch_size=5).load_state_dict({"epoch": 0, "batches": 2, "batch_size": 4})
    with pytest.raises(ValueError, match="exceeds"):
        _loader(dataset, batch_size=64)
    with pytest.raises(ValueError, match="drop_last"):
        ResumableDataLoader(dataset, sampler=EpochShardSampler(40), batch_size=4, drop_last=False)
