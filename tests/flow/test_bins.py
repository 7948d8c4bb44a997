from __future__ import annotations

import torch

from trellis2.flow import BinAccumulator, timestep_bins


def test_bins_split_t_in_tenths_and_t_one_lands_in_the_last_bin():
    t = torch.tensor([0.0, 0.05, 0.1, 0.55, 0.99, 1.0])
    v = torch.tensor([1.0, 3.0, 5.0, 7.0, 9.0, 11.0])
    means, counts = timestep_bins(t, v)
    assert counts.tolist() == [2, 1, 0, 0, 0, 1, 0, 0, 0, 2]
    assert means.tolist() == [2.0, 5.0, 0, 0, 0, 7.0, 0, 0, 0, 10.0]


def test_accumulator_sums_over_updates_and_resets():
    acc = BinAccumulator(num_bins=4)
    assert not acc
    acc.update(torch.tensor([0.1, 0.9]), torch.tensor([1.0, 2.0]))
    acc.update(torch.tensor([0.2, 0.3]), torch.tensor([3.0, 4.0]))
    assert acc.counts.tolist() == [2, 1, 0, 1] and acc.sums.tolist() == [4.0, 4.0, 0.0, 2.0]
    acc.reset()
    assert not acc
