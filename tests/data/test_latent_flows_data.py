"""Latent data of the shape / material flows: joined latent folders, ``concat_latent`` batches, the token
budget, equal batch counts over ranks, and the statistics files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from trellis2.data import format as fmt
from trellis2.data.latents import LatentDataModule
from trellis2.data.encode import LatentStats
from trellis2.data.latents import join_latents, make_synthetic_latents, stats_path
from trellis2.data.shards import ShardWriter, read_manifest, write_manifest
from trellis2.sparse import SparseTensor

C = 4


def _latent_folder(out, name, keys_tokens, seed, coords_shift=0, splits=("train", "val")):
    """A latent dataset: per key a random (L, C) latent on L distinct voxels, the manifest and stats."""
    rng = np.random.default_rng(seed)
    records, stats = [], LatentStats(C)
    for split in splits:
        with ShardWriter(out, split, max_samples=3) as writer:
            for key, n in keys_tokens[split]:
                cells = np.random.default_rng(int(key[1:]) + 100 * ord(key[0])).permutation(8 ** 3)[:n]
                coords = np.stack(np.unravel_index(np.sort(cells), (8, 8, 8)), 1).astype(np.int32) + coords_shift
                feats = rng.normal(2.0, 3.0, (n, C)).astype(np.float32)
                if split == "train":
                    stats.update(feats)
                row = {f"num_tokens_{name}": n, f"has_ss_{name}": True}
                writer.write(key, {fmt.latent_field(name): fmt.encode_npz({"feats": feats, "coords": coords}),
                                   fmt.META: fmt.encode_json(row)}, row)
        records += [r for p in writer.committed
                    for r in json.loads(p.with_name(p.name[:-4] + ".index.json").read_text())["samples"]]
    write_manifest(out, records)
    stats_path(out, name).write_text(json.dumps({"name": name, **stats.result()}))
    return out


def _keys(n_train=7, n_val=3):
    return {"train": [(f"a{i:02d}", 5 + 3 * i) for i in range(n_train)],
            "val": [(f"v{i:02d}", 6 + i) for i in range(n_val)]}


def test_join_latents_gives_material_batches_with_the_shape_latent_on_the_same_voxels(tmp_path):
    keys = _keys()
    shape = _latent_folder(tmp_path / "shape", "shape_t", keys, 0)
    material = _latent_folder(tmp_path / "material", "material_t", keys, 1)
    summary = join_latents(material, [shape], tmp_path / "joined", progress=False)
    assert summary == {"samples": {"train": 7, "val": 3}, "missing": 0}
    assert stats_path(tmp_path / "joined", "shape_t").is_file() and stats_path(tmp_path / "joined", "material_t").is_file()

    dm = LatentDataModule(str(tmp_path / "joined"), latent="material_t", concat_latent="shape_t", max_voxels=40,
                          num_workers=0, shuffle_buffer=2)
    dm.setup("fit")
    seen = {}
    for batch in dm.train_dataloader():
        lat, shp = batch["latent"], batch["shape_latent"]
        assert isinstance(lat, SparseTensor) and isinstance(shp, SparseTensor)
        assert shp.structure is lat.structure  # shared voxels: the material flow's concat_cond
        assert int(batch["num_tokens"].sum()) <= 40 or len(batch["keys"]) == 1  # the token budget
        for k, sl in zip(batch["keys"], lat.layout):
            seen[k] = (lat.feats[sl].clone(), shp.feats[sl].clone())
    assert sorted(seen) == [k for k, _ in keys["train"]]
    # the features are those of the two source folders, by key
    raw_shape = {k: v for k, v in _read_all(shape, "shape_t").items()}
    for k, (m, s) in seen.items():
        assert torch.equal(s, torch.from_numpy(raw_shape[k]))
        assert not torch.equal(m, s)


def _read_all(folder, name):
    from trellis2.data.shards import list_shards
    from trellis2.data.stream import SkipStats, iter_shard_samples

    out = {}
    for p in list_shards(folder, "train"):
        for raw in iter_shard_samples([str(p)], SkipStats()):
            out[raw["__key__"]] = fmt.decode_npz(raw[fmt.latent_field(name)])["feats"]
    return out


def test_concat_latent_on_other_voxels_is_refused_with_the_reason(tmp_path):
    keys = _keys(3, 0)
    shape = _latent_folder(tmp_path / "shape", "shape_t", keys, 0, coords_shift=1, splits=("train",))
    material = _latent_folder(tmp_path / "material", "material_t", keys, 1, splits=("train",))
    join_latents(material, [shape], tmp_path / "joined", splits=("train",), progress=False)
    dm = LatentDataModule(str(tmp_path / "joined"), latent="material_t", concat_latent="shape_t", max_voxels=100,
                          num_workers=0, val_split=None)
    dm.setup("fit")
    with pytest.raises(RuntimeError, match="coords differ from those of latent material_t"):
        next(iter(dm._streams["train"]))


def test_join_latents_leaves_out_samples_missing_from_the_other_folder(tmp_path):
    keys = _keys(4, 0)
    material = _latent_folder(tmp_path / "material", "material_t", keys, 1, splits=("train",))
    shape = _latent_folder(tmp_path / "shape", "shape_t", {"train": keys["train"][:3]}, 0, splits=("train",))
    summary = join_latents(material, [shape], tmp_path / "joined", splits=("train",), progress=False)
    assert summary == {"samples": {"train": 3}, "missing": 1}
    with pytest.raises(FileExistsError, match="already holds a manifest"):
        join_latents(material, [shape], tmp_path / "joined", progress=False)


@pytest.mark.parametrize("split", ["train", "val"])
def test_every_rank_gets_the_same_number_of_token_budget_batches(tmp_path, split):
    data = _latent_folder(tmp_path / "shape", "shape_t", _keys(9, 5), 0)
    counts, keys = [], []
    for rank in range(2):
        dm = LatentDataModule(str(data), latent="shape_t", max_voxels=30, num_workers=0, shuffle_buffer=2)
        dm._distributed = lambda rank=rank: (rank, 2)
        dm.setup("fit")
        batches = list(dm._streams[split])
        counts.append(len(batches))
        keys += [k for b in batches if not b["is_padding"] for k in b["keys"]]
        assert all(int(b["num_tokens"].sum()) <= 30 or len(b["keys"]) == 1 for b in batches)
    assert counts[0] == counts[1] > 0
    if split == "val":  # evaluation covers every sample exactly once over the ranks
        assert sorted(keys) == [k for k, _ in _keys(9, 5)["val"]]


def test_stats_file_holds_the_training_split_statistics(tmp_path):
    data = _latent_folder(tmp_path / "shape", "shape_t", _keys(), 0)
    stats = json.loads(stats_path(data, "shape_t").read_text())
    feats = np.concatenate(list(_read_all(data, "shape_t").values()), 0)
    np.testing.assert_allclose(stats["mean"], feats.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["std"], feats.std(0), rtol=1e-4)
    assert stats["count"] == len(feats)


def test_ctrl_c_while_making_synthetic_latents_is_continued_by_the_next_call(tmp_path, ctrl_c_at_sample):
    """Ctrl-C during the O-Voxel preparation of a synthetic latent set reaches the caller; the next call
    continues that preparation (not taking the partial O-Voxel folder for a finished one) and encodes all."""
    options = dict(num=3, seed=2, resolution=32, num_views=1, view_size=32, val_fraction=0.0)
    ctrl_c_at_sample(2)
    with pytest.raises(KeyboardInterrupt):
        make_synthetic_latents(tmp_path / "latents", **options)
    assert not (tmp_path / "latents" / "manifest.json").exists()
    ctrl_c_at_sample(None)
    make_synthetic_latents(tmp_path / "latents", **options)
    assert len(read_manifest(tmp_path / "latents_ovoxel")) == 3
    assert len(read_manifest(tmp_path / "latents")) == 3
