"""Occupancy grids from O-Voxel shards (the sparse-structure VAE's data)."""

from __future__ import annotations

import pytest
import torch

from trellis2.data.occupancy import OccupancyDataModule, dense_occupancy, occupancy_cells
from trellis2.registry import DATAMODULES


def test_cells_are_the_unique_coarse_coords():
    g = torch.Generator().manual_seed(0)
    coords = torch.randint(0, 256, (5000, 3), generator=g)
    cells = occupancy_cells(coords, 256, 64)
    expected = {tuple(c) for c in (coords // 4).tolist()}
    assert {tuple(c) for c in cells.tolist()} == expected and len(cells) == len(expected)
    assert torch.equal(occupancy_cells(cells, 64, 64), cells)  # same resolution: the voxels themselves
    occ = dense_occupancy([cells, cells[:10]], 64)
    assert occ.shape == (2, 1, 64, 64, 64) and int(occ[0].sum()) == len(cells) and int(occ[1].sum()) == 10
    assert occ[0, 0, cells[0, 0], cells[0, 1], cells[0, 2]] == 1


@pytest.mark.parametrize("res, grid", [(96, 64), (32, 64), (64, 0)])
def test_grid_must_divide_the_resolution(res, grid):
    with pytest.raises(ValueError, match="must divide"):
        occupancy_cells(torch.zeros(1, 3, dtype=torch.int64), res, grid)


def test_coords_outside_the_grid_are_refused():
    with pytest.raises(ValueError, match="outside"):
        occupancy_cells(torch.tensor([[0, 0, 64]]), 64, 16)


def test_datamodule_yields_the_grids_of_every_sample(synthetic_shards):
    from trellis2.data.datamodules import OVoxelDecoder
    from trellis2.data.shards import list_shards, read_manifest
    from trellis2.data.stream import SkipStats, iter_shard_samples

    assert DATAMODULES.get("occupancy") is OccupancyDataModule
    dm = OccupancyDataModule(str(synthetic_shards), resolution=64, grid=32, batch_size=3, num_workers=0,
                             shuffle_buffer=1, val_split="val")
    dm.setup("fit")
    decode = OVoxelDecoder(64, with_mesh=False)
    want = {}
    for raw in iter_shard_samples([str(p) for p in list_shards(synthetic_shards, "val")], SkipStats()):
        s = decode(raw)
        want[s["key"]] = dense_occupancy([occupancy_cells(s["coords"], 64, 32)], 32)[0]
    got = {}
    for batch in dm.val_dataloader():
        if batch.get("is_padding"):
            continue
        occ = batch["occupancy"]
        assert occ.dtype == torch.float32 and occ.shape[1:] == (1, 32, 32, 32) and occ.shape[0] <= 3
        assert torch.equal(batch["num_cells"], occ.flatten(1).sum(1).long())
        got.update(zip(batch["keys"], occ))
    assert set(got) == set(want) == {r["key"] for r in read_manifest(synthetic_shards) if r["split"] == "val"}
    assert all(torch.equal(got[k], want[k]) for k in want)
    train = next(iter(dm.train_dataloader()))
    assert train["occupancy"].shape == (3, 1, 32, 32, 32) and train["occupancy"].sum() > 0


def test_datamodule_refuses_voxel_budgets_and_bad_grids(synthetic_shards):
    with pytest.raises(ValueError, match="batch_size"):
        OccupancyDataModule(str(synthetic_shards), resolution=64, grid=64, batch_size=2, max_voxels=10)
    with pytest.raises(ValueError, match="must divide"):
        OccupancyDataModule(str(synthetic_shards), resolution=64, grid=48, batch_size=2)


def test_batch_stats_read_sizes_only():
    occ = torch.zeros(3, 1, 8, 8, 8)
    assert OccupancyDataModule.batch_stats(None, {"occupancy": occ}) == {"samples": 3, "cells": 3 * 512}
