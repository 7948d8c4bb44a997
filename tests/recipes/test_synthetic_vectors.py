from __future__ import annotations

import torch

from trellis2.recipes.synthetic_vectors import SyntheticVectors, SyntheticVectorsDataModule


def test_samples_are_a_pure_function_of_seed_and_index():
    a, b = SyntheticVectors(16, 5, 3, seed=1), SyntheticVectors(16, 5, 3, seed=1)
    for i in (0, 7, 15):
        assert torch.equal(a[i]["x"], b[i]["x"]) and torch.equal(a[i]["y"], b[i]["y"])
    assert not torch.equal(a[0]["x"], a[1]["x"])
    assert not torch.equal(a[0]["x"], SyntheticVectors(16, 5, 3, seed=2)[0]["x"])
    x = a[3]["x"]
    assert torch.allclose(a[3]["y"], torch.sin(x @ a.proj_in) @ a.proj_out)


def test_train_and_validation_do_not_overlap_and_batches_report_counts():
    dm = SyntheticVectorsDataModule(num_train=32, num_val=8, batch_size=4)
    dm.setup("fit")
    train_idx = {i for b in dm.train_dataloader() for i in b["index"].tolist()}
    val_idx = {i for b in dm.val_dataloader() for i in b["index"].tolist()}
    assert train_idx == set(range(32)) and val_idx == set(range(32, 40))
    assert dm.batch_stats(next(iter(dm.train_dataloader()))) == {"samples": 4}
