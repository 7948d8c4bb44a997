"""Latent normalisation: per-channel (z − mean) / std of dense and sparse latents."""

from __future__ import annotations

import pytest
import torch

from trellis2.flow.normalization import LatentNormalization
from trellis2.sparse import SparseTensor


def test_latent_normalisation_round_trip_and_bad_stats():
    norm = LatentNormalization(8, mean=list(range(8)), std=[2.0] * 8)
    z = torch.randn(2, 8, 4, 4, 4)
    assert torch.allclose(norm.denormalize(norm.normalize(z)), z, atol=1e-6)
    assert torch.allclose(norm.normalize(z)[:, 3], (z[:, 3] - 3) / 2)
    with pytest.raises(ValueError, match="1 or 8 values"):
        LatentNormalization(8, mean=[0.0, 1.0])
    with pytest.raises(ValueError, match="std must be > 0"):
        LatentNormalization(8, std=0.0)


def test_sparse_latents_normalise_their_features_per_channel():
    norm = LatentNormalization(4, mean=[1.0, 2.0, 3.0, 4.0], std=[2.0] * 4)
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.int32)
    z = SparseTensor(torch.randn(3, 4), coords)
    out = norm.normalize(z)
    assert out.structure is z.structure
    torch.testing.assert_close(out.feats, (z.feats - torch.tensor([1.0, 2.0, 3.0, 4.0])) / 2.0)
    torch.testing.assert_close(norm.denormalize(out).feats, z.feats)
    with pytest.raises(ValueError, match="need 4 values"):
        LatentNormalization(4, mean=[0.0, 1.0])
