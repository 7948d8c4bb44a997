"""Fixtures of the data tests: a small prepared dataset of synthetic PBR assets (made once per session)."""

from __future__ import annotations

import pytest

from trellis2.data import stages
from trellis2.data.prepare import PrepareConfig, prepare
from trellis2.data.synthetic import write_synthetic_assets


@pytest.fixture(scope="session")
def synthetic_shards(tmp_path_factory):
    """10 synthetic assets prepared at 32³ and 64³ with 2 views of 32²: 7 train samples in 3 shards
    (uneven), 3 val samples in 1 shard (split given by a CSV list)."""
    root = tmp_path_factory.mktemp("synthetic_shards")
    paths = write_synthetic_assets(root / "assets", num=10, seed=0, progress=False)
    csv = root / "assets.csv"
    csv.write_text("path,score,split\n" + "".join(
        f"assets/{p.name},{i / 2:.1f},{'val' if i in (2, 5, 8) else 'train'}\n" for i, p in enumerate(paths)))
    out = root / "shards"
    summary = prepare(PrepareConfig(inputs=[str(csv)], output=str(out), resolutions=[32, 64], num_views=2,
                                    view_size=32, shard_max_samples=3, progress=False))
    assert summary["failed"] == 0, summary
    return out


@pytest.fixture
def ctrl_c_at_sample(monkeypatch):
    """``ctrl_c_at_sample(n)``: from now on the n-th O-Voxel sample built in this process raises
    ``KeyboardInterrupt`` (Ctrl-C in the middle of an in-process ``prepare``); returns the list of the asset
    paths the builder was called with. ``ctrl_c_at_sample(None)`` puts the real builder back."""
    real_call = stages.OVoxelSampleBuilder.__call__

    def arm(n):
        calls = []
        if n is None:
            monkeypatch.setattr(stages.OVoxelSampleBuilder, "__call__", real_call)
            return calls

        def interrupting(self, task):
            calls.append(task.path)
            if len(calls) == n:
                raise KeyboardInterrupt
            return real_call(self, task)

        monkeypatch.setattr(stages.OVoxelSampleBuilder, "__call__", interrupting)
        return calls

    return arm
