"""trellis2.data.encode (what tools/encode_latents.py runs): a trained SC-VAE encoder over prepared shards →
latent shards the flow data module reads, with structure occupancy and per-channel statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from trellis2.data.encode import encode_dataset
from trellis2.models import load_model
from trellis2.models.scvae import SCVAEEncoder
from trellis2.train.config import compose_config
from trellis2.train.run import train


@pytest.mark.slow
def test_encode_latents_end_to_end(tmp_path):
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # as the one_torch_thread fixture of tests/conftest.py
    try:
        _encode_latents_end_to_end(tmp_path)
    finally:
        torch.set_num_threads(previous)


def _encode_latents_end_to_end(tmp_path):
    from trellis2.data import format as fmt
    from trellis2.data.datamodules import OVoxelDecoder, collate_ovoxel, materialize
    from trellis2.data.latents import LatentDataModule
    from trellis2.data.shards import list_shards, read_manifest
    from trellis2.data.stream import SkipStats, iter_shard_samples
    from trellis2.models.scvae import encode_shape_features

    run = tmp_path / "run"
    cfg = compose_config(["+experiment=scvae_stage1", "debug=fast"], output_dir=run)
    summary = train(cfg)
    data_dir, res = cfg.data.path, int(cfg.data.resolution)
    encoder = load_model(summary["last_checkpoint"], export="encoder", expect=SCVAEEncoder)
    out = tmp_path / "latents"
    result = encode_dataset(encoder, data_dir, out, "shape_32", res, progress=False)
    rows = read_manifest(out)
    source = {r["key"]: r for r in read_manifest(data_dir)}
    assert len(rows) == len(source) and sum(result["samples"].values()) == len(rows)
    assert all(r["has_ss_shape_32"] and r["split"] == source[r["key"]]["split"] for r in rows)

    decode = OVoxelDecoder(res, with_mesh=False)
    encoder.eval()
    train_tokens = 0
    for split in ("train", "val"):
        raw_src = {s["__key__"]: s for s in iter_shard_samples([str(p) for p in list_shards(data_dir, split)], SkipStats())}
        for raw in iter_shard_samples([str(p) for p in list_shards(out, split)], SkipStats()):
            z = fmt.decode_npz(raw[fmt.latent_field("shape_32")])
            occ = fmt.decode_npy(raw[fmt.ss_field("shape_32")])
            sample = decode(raw_src[raw["__key__"]])
            c = sample["coords"].to(torch.int64)
            expected = torch.unique(c // 16, dim=0).numpy()
            assert np.array_equal(z["coords"], expected)  # latent voxels = unique(coords // 16), sorted
            assert occ.shape == (res // 16,) * 3 and int(occ.sum()) == len(expected)
            assert occ[tuple(expected.T)].all()
            x = materialize(collate_ovoxel([sample]))["shape"]
            with torch.no_grad():
                mean = encoder(x.replace(encode_shape_features(x.feats[:, :3], x.feats[:, 3:6] > 0.5))).mean
            np.testing.assert_allclose(z["feats"], mean.numpy(), rtol=1e-4, atol=1e-5)
            if split == "train":
                train_tokens += len(expected)
    stats = json.loads((out / "latent_shape_32_stats.json").read_text())
    assert stats["count"] == train_tokens and len(stats["mean"]) == len(stats["std"]) == encoder.latent_channels
    assert all(s >= 0 for s in stats["std"])

    dm = LatentDataModule(path=str(out), latent="shape_32", ss="shape_32", image_size=None, num_workers=0, max_voxels=1000)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["latent"].feats.shape[1] == encoder.latent_channels and batch["ss"].shape[1:] == (res // 16,) * 3

    with pytest.raises(FileExistsError):
        encode_dataset(encoder, data_dir, out, "shape_32", res, progress=False)
