"""SS latents: the sparse-structure encoder over prepared shards writes one 8×g³ latent per asset (its
posterior mean on the occupancy grid) with per-channel statistics beside the set, read back by the
flow data module."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from trellis2.data import format as fmt
from trellis2.data.encode import encode_dataset
from trellis2.models import load_model
from trellis2.models.ss_vae import SSVAEEncoder

RES, GRID = 32, 32
TINY = {"in_channels": 1, "latent_channels": 8, "num_res_blocks": 1, "num_res_blocks_middle": 1,
        "channels": [8, 16, 32], "use_fp16": False}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    from trellis2.data.prepare import PrepareConfig, prepare
    from trellis2.data.synthetic import write_synthetic_assets

    root = tmp_path_factory.mktemp("ss_shards")
    write_synthetic_assets(root / "assets", num=4, seed=1, progress=False)
    summary = prepare(PrepareConfig(inputs=[str(root / "assets")], output=str(root / "shards"), resolutions=[RES],
                                    num_views=1, view_size=16, val_fraction=0.25, progress=False))
    assert summary["failed"] == 0, summary
    return root / "shards"


@pytest.fixture(scope="module")
def official_encoder(tmp_path_factory):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    enc = load_model({"name": "SparseStructureEncoder", "args": TINY})
    for p in enc.parameters():  # non-trivial weights (conv2 starts at zero)
        torch.nn.init.normal_(p, std=0.2)
    folder = tmp_path_factory.mktemp("ckpts")
    (folder / "ss_enc_tiny.json").write_text(json.dumps({"name": "SparseStructureEncoder", "args": TINY}))
    save_file({k: v.half().contiguous() for k, v in enc.state_dict().items()}, str(folder / "ss_enc_tiny.safetensors"))
    return folder / "ss_enc_tiny.safetensors"


@pytest.mark.usefixtures("one_torch_thread")
def test_ss_latents_and_their_statistics(shards, official_encoder, tmp_path):
    from trellis2.data.datamodules import OVoxelDecoder
    from trellis2.data.latents import LatentDataModule
    from trellis2.data.occupancy import dense_occupancy, occupancy_cells
    from trellis2.data.shards import list_shards, read_manifest
    from trellis2.data.stream import SkipStats, iter_shard_samples

    enc = load_model(official_encoder, expect=SSVAEEncoder).eval()
    out = tmp_path / "latents"
    result = encode_dataset(None, shards, out, None, RES, ss_encoder=enc, ss_name="ss32", ss_grid=GRID, progress=False)
    rows = read_manifest(out)
    source = {r["key"]: r for r in read_manifest(shards)}
    assert len(rows) == len(source) and all(r["has_ss_ss32"] for r in rows)
    decode = OVoxelDecoder(RES, with_mesh=False)
    train = []
    for split in ("train", "val"):
        src = {s["__key__"]: s for s in iter_shard_samples([str(p) for p in list_shards(shards, split)], SkipStats())}
        for raw in iter_shard_samples([str(p) for p in list_shards(out, split)], SkipStats()):
            z = fmt.decode_npy(raw[fmt.ss_field("ss32")])
            assert z.shape == (8, GRID // 4, GRID // 4, GRID // 4) and z.dtype == np.float32
            assert fmt.view_fields(raw) == fmt.view_fields(src[raw["__key__"]])  # prompt views copied
            coords = decode(src[raw["__key__"]])["coords"]
            with torch.no_grad():
                want = enc(dense_occupancy([occupancy_cells(coords, RES, GRID)], GRID)).mean[0].numpy()
            np.testing.assert_allclose(z, want, rtol=1e-4, atol=1e-5)  # batched vs alone
            if split == "train":
                train.append(z)
    stats = json.loads((out / "ss_ss32_stats.json").read_text())
    cells = np.concatenate([z.reshape(8, -1) for z in train], 1)
    assert stats["count"] == cells.shape[1] == len(train) * (GRID // 4) ** 3
    np.testing.assert_allclose(stats["mean"], cells.mean(1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["std"], cells.std(1), rtol=1e-4, atol=1e-6)
    assert result["ss_stats"] == str(out / "ss_ss32_stats.json") and "stats" not in result

    dm = LatentDataModule(path=str(out), ss="ss32", image_size=None, num_workers=0, max_voxels=2)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["ss"].shape[1:] == (8, GRID // 4, GRID // 4, GRID // 4)


def test_bad_requests_are_refused(shards, official_encoder, tmp_path):
    enc = load_model(official_encoder, expect=SSVAEEncoder)
    with pytest.raises(ValueError, match="and/or"):
        encode_dataset(None, shards, tmp_path / "a", None, RES)
    with pytest.raises(ValueError, match="must divide"):
        encode_dataset(None, shards, tmp_path / "b", None, RES, ss_encoder=enc, ss_name="x", ss_grid=64)
    with pytest.raises(ValueError, match="field name"):
        encode_dataset(None, shards, tmp_path / "c", None, RES, ss_encoder=enc, ss_name="bad-name", ss_grid=32)
    with pytest.raises(FileNotFoundError, match="next to it"):
        (tmp_path / "lone.safetensors").write_bytes(official_encoder.read_bytes())
        load_model(tmp_path / "lone.safetensors", expect=SSVAEEncoder)
