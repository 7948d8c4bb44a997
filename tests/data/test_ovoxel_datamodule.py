import io
import logging
import tarfile

import pytest
import torch

from trellis2.data.datamodules import OVoxelDataModule, materialize
from trellis2.data.shards import list_shards, read_manifest
from trellis2.ovoxel import mesh_to_ovoxel
from trellis2.ovoxel import load_asset
from trellis2.sparse import SparseTensor


def test_prepared_layout(synthetic_shards):
    rows = read_manifest(synthetic_shards)
    assert sorted(r["split"] for r in rows).count("val") == 3 and len(rows) == 10
    assert len(list_shards(synthetic_shards, "train")) == 3 and len(list_shards(synthetic_shards, "val")) == 1
    for r in rows:
        assert len(r["key"]) == 64 and "." not in r["key"]
        assert r["num_voxels_32"] > 0 and r["num_voxels_64"] > r["num_voxels_32"]
        assert r["has_material"] and r["z_up"]
        assert r["score"] is not None
    with tarfile.open(list_shards(synthetic_shards, "train")[0]) as t:
        names = t.getnames()
    key = names[0].split(".", 1)[0]
    fields = {n.split(".", 1)[1] for n in names if n.startswith(key)}
    assert fields == {"meta.json", "ovoxel_32.ovx", "ovoxel_64.ovx", "mesh.npz", "views.json",
                      "view_000.webp", "view_001.webp"}


def test_shard_sample_equals_direct_conversion(synthetic_shards):
    row = [r for r in read_manifest(synthetic_shards) if r["split"] == "train"][0]
    dm = OVoxelDataModule(path=str(synthetic_shards), resolution=64, with_material=True, num_workers=0,
                          max_voxels=10**9, val_split=None)
    dm.setup("fit")
    stream = dm._streams["train"]
    stream.set_epoch(0)
    sample = None
    for batch in stream:
        if row["key"] in batch["keys"]:
            sample = materialize(batch)
            break
    assert sample is not None
    i = sample["keys"].index(row["key"])
    shape = sample["shape"].unbind()[i]
    asset = load_asset(row["source"])  # the default frame, as prepare (z_up=auto) used
    ref = mesh_to_ovoxel(asset.vertices, asset.faces, 64).sort()
    got_coords = shape.coords[:, 1:].to(torch.int64)
    order = torch.argsort(got_coords[:, 0] * 64 * 64 + got_coords[:, 1] * 64 + got_coords[:, 2])
    ref_keys = ref.coords.to(torch.int64)
    ref_order = torch.argsort(ref_keys[:, 0] * 64 * 64 + ref_keys[:, 1] * 64 + ref_keys[:, 2])
    assert torch.equal(got_coords[order], ref_keys[ref_order])
    assert torch.equal(shape.feats[order, 3:].bool(), ref.flags[ref_order])
    dv_err = (shape.feats[order, :3] - ref.dual_vertices[ref_order]).abs().max()
    assert dv_err <= 1 / 255 + 1e-6  # uint8 storage
    mesh = sample["meshes"][i]
    assert torch.allclose(mesh["vertices"], torch.as_tensor(asset.vertices))
    assert mesh["face_uvs"].shape == (len(asset.faces), 3, 2)


def test_batches_respect_voxel_budget_and_layout(synthetic_shards):
    dm = OVoxelDataModule(path=str(synthetic_shards), resolution=32, with_material=True, max_voxels=6000,
                          num_workers=2, shuffle_buffer=2)
    dm.setup("fit")
    n = 0
    for batch in dm.train_dataloader():
        n += 1
        shape, material = batch["shape"], batch["material"]
        assert isinstance(shape, SparseTensor) and shape.feats.shape[1] == 6
        assert material.feats.shape == (shape.feats.shape[0], 6)
        assert material.feats.min() >= -1 and material.feats.max() <= 1
        dv, flags = shape.feats[:, :3], shape.feats[:, 3:]
        assert dv.min() >= 0 and dv.max() <= 1 and set(flags.unique().tolist()) <= {0.0, 1.0}
        b = shape.coords[:, 0]
        assert (b[1:] >= b[:-1]).all() and int(b.max()) + 1 == len(batch["keys"])  # contiguous batch rows
        assert torch.equal(torch.bincount(b.long()), batch["num_voxels"])
        assert int(batch["num_voxels"].sum()) <= 6000 or len(batch["keys"]) == 1
        assert len(batch["meshes"]) == len(batch["keys"])
    assert n == len(dm.train_dataloader())
    val = list(dm.val_dataloader())
    keys = [k for b in val if not b["is_padding"] for k in b["keys"]]
    assert sorted(keys) == sorted(r["key"] for r in read_manifest(synthetic_shards) if r["split"] == "val")


def test_filters_from_the_manifest(synthetic_shards):
    rows = [r for r in read_manifest(synthetic_shards) if r["split"] == "train"]
    limit = sorted(r["num_voxels_32"] for r in rows)[3]
    dm = OVoxelDataModule(path=str(synthetic_shards), resolution=32, max_sample_voxels=limit, min_score=1.0,
                          num_workers=0, val_split=None, with_mesh=False, max_voxels=10**9)
    dm.setup("fit")
    expected = {r["key"] for r in rows if r["num_voxels_32"] <= limit and r["score"] >= 1.0}
    seen = set()
    for epoch in range(3):
        dm._streams["train"].set_epoch(epoch)
        for b in dm._streams["train"]:
            seen.update(b["keys"])
    assert seen == expected


def _rewrite_member(shard, key, field, mutate):
    with tarfile.open(shard) as t:
        members = [(m, t.extractfile(m).read()) for m in t.getmembers()]
    with tarfile.open(shard, "w") as t:
        for m, data in members:
            if m.name == f"{key}.{field}":
                data = mutate(data)
            t.addfile(m, io.BytesIO(data))


def test_corrupted_ovoxel_member_is_skipped_with_a_logged_count(synthetic_shards, tmp_path, caplog):
    import shutil

    data = tmp_path / "copy"
    shutil.copytree(synthetic_shards, data)
    shard = list_shards(data, "val")[0]
    with tarfile.open(shard) as t:
        key = t.getnames()[0].split(".", 1)[0]

    def flip(b):
        arr = bytearray(b)
        arr[len(arr) // 2] ^= 0xFF  # one flipped byte inside the payload: the section CRC catches it
        return bytes(arr)

    _rewrite_member(shard, key, "ovoxel_32.ovx", flip)
    dm = OVoxelDataModule(path=str(data), resolution=32, num_workers=0, max_voxels=10**9)
    dm.setup("validate")
    with caplog.at_level(logging.WARNING, logger="trellis2.data"):
        batches = [dm.on_after_batch_transfer(b, 0) for b in dm.val_dataloader()]
    keys = [k for b in batches if not b["is_padding"] for k in b["keys"]]
    assert key not in keys and len(keys) == 2
    assert sum(b["num_skipped"] for b in batches) == 1 and dm.skipped_samples == 1
    assert any("skipping corrupt sample" in r.message and key in r.message for r in caplog.records)
    assert any("skipped 1 corrupt samples" in r.message for r in caplog.records)


def test_compact_parts_expand_exactly(synthetic_shards):
    from trellis2.data.datamodules import OVoxelDecoder, collate_ovoxel
    from trellis2.ovoxel import from_bytes
    from webdataset.tariterators import tarfile_samples

    raws = list(tarfile_samples([{"url": str(list_shards(synthetic_shards, "train")[0])}]))
    dec = OVoxelDecoder(32, with_material=True, with_mesh=False)
    batch = materialize(collate_ovoxel([dec(r) for r in raws]))
    for i, (raw, shape, material) in enumerate(zip(raws, batch["shape"].unbind(), batch["material"].unbind())):
        ov = from_bytes(raw["ovoxel_32.ovx"])
        assert torch.equal(shape.coords[:, 1:], ov.coords.to(torch.int32))
        assert torch.equal(shape.feats[:, :3], ov.dual_vertices)  # u8/255 both ways: bit-identical
        assert torch.equal(shape.feats[:, 3:], ov.flags.float())
        ref = torch.cat([ov.attrs[a] for a in ("base_color", "metallic", "roughness", "alpha")], 1)
        assert torch.allclose(material.feats, ref.float() / 255 * 2 - 1)


def test_lightning_fit_with_workers_builds_sparse_tensors_after_transfer(synthetic_shards):
    import lightning.pytorch as pl

    class Probe(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(6))
            self.types = set()

        def training_step(self, batch, batch_idx):
            self.types.add(type(batch["shape"]).__name__)
            return (batch["shape"].feats * self.w).mean() + self.w.square().sum()

        def validation_step(self, batch, batch_idx):
            self.types.add(type(batch["shape"]).__name__)

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    dm = OVoxelDataModule(path=str(synthetic_shards), resolution=32, max_voxels=8000, num_workers=2,
                          with_mesh=False)
    model = Probe()
    trainer = pl.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(model, datamodule=dm)
    assert model.types == {"SparseTensor"}
    assert trainer.global_step == 2 * len(dm.train_dataloader())


def test_synthetic_option_prepares_data_on_first_use(tmp_path):
    out = tmp_path / "synthetic_shards"
    dm = OVoxelDataModule(path=str(out), resolution=32, num_workers=0, max_voxels=20000, with_mesh=False,
                          synthetic={"num": 4, "seed": 3, "resolutions": [32], "val_fraction": 0.0})
    dm.prepare_data()
    assert (out / "manifest.parquet").is_file() and len(read_manifest(out)) == 4
    mtime = (out / "manifest.parquet").stat().st_mtime_ns
    dm.prepare_data()  # already there: nothing redone
    assert (out / "manifest.parquet").stat().st_mtime_ns == mtime
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    assert batches and all(isinstance(b["shape"], SparseTensor) for b in batches)


def test_ctrl_c_during_synthetic_preparation_stops_the_run_and_the_next_run_completes_it(tmp_path, ctrl_c_at_sample):
    """Ctrl-C while the synthetic dataset is prepared reaches the caller as a KeyboardInterrupt (not an error
    about an empty dataset), and the next ``prepare_data`` continues the interrupted preparation instead of
    taking the partial folder for a finished dataset."""
    out = tmp_path / "synthetic_shards"
    options = dict(path=str(out), resolution=32, num_workers=0, max_voxels=20000, with_mesh=False,
                   synthetic={"num": 4, "seed": 3, "resolutions": [32], "val_fraction": 0.0, "progress": False})
    ctrl_c_at_sample(2)
    with pytest.raises(KeyboardInterrupt):
        OVoxelDataModule(**options).prepare_data()
    assert len(read_manifest(out)) == 1  # the sample finished before Ctrl-C is committed
    ctrl_c_at_sample(None)
    dm = OVoxelDataModule(**options)
    dm.prepare_data()
    assert len(read_manifest(out)) == 4
    dm.setup("fit")
    assert list(dm.train_dataloader())


def test_datamodule_mixes_datasets_by_weight(synthetic_shards):
    dm = OVoxelDataModule(datasets=[{"path": str(synthetic_shards), "weight": 3.0, "name": "a"},
                                    {"path": str(synthetic_shards), "weight": 1.0, "name": "b"}],
                          resolution=32, num_workers=0, max_voxels=1, with_mesh=False, val_split=None,
                          batches_per_epoch=400)
    dm.setup("fit")
    names = [n for b in dm.train_dataloader() for n in b["datasets"]]
    assert len(names) == 400 and set(names) == {"a", "b"}
    assert 0.68 < names.count("a") / len(names) < 0.82
