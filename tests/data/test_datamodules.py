import numpy as np
import pytest
import torch

from trellis2.data import format as fmt
from trellis2.data.latents import LatentDataModule
from trellis2.data.shards import ShardWriter, scan_shards, write_manifest
from trellis2.registry import DATAMODULES


def _write_latents(out, n=12, per_shard=4, seed=0):
    rng = np.random.default_rng(seed)
    with ShardWriter(out, "train", max_samples=per_shard) as w:
        for i in range(n):
            L = int(rng.integers(10, 50))
            coords = rng.integers(0, 32, size=(L, 3)).astype(np.uint8)
            feats = rng.normal(size=(L, 8)).astype(np.float16)
            img = rng.integers(0, 256, size=(20, 20, 4), dtype=np.uint8)
            meta = {"num_tokens_shape": L, "has_ss_grid": True, "score": float(i)}
            w.write(f"k{i:03d}", {
                "meta.json": fmt.encode_json(meta),
                fmt.latent_field("shape"): fmt.encode_npz({"feats": feats, "coords": coords}),
                fmt.ss_field("grid"): fmt.encode_npy(rng.normal(size=(8, 4, 4, 4)).astype(np.float32)),
                fmt.view_field(0): fmt.encode_image(img),
                fmt.view_field(1): fmt.encode_image(img[::-1].copy()),
            }, meta)
    write_manifest(out, scan_shards(out).records.values())


def test_latent_datamodule_batches_by_token_budget(tmp_path):
    _write_latents(tmp_path)
    dm = DATAMODULES.get("latent")(path=str(tmp_path), latent="shape", ss="grid", image_size=16, max_voxels=100,
                                   num_workers=0, val_split=None, min_score=2.0)
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    assert len(batches) == len(dm._streams["train"]) > 0
    for b in batches:
        lat = b["latent"]
        assert lat.feats.dtype == torch.float32 and lat.feats.shape[1] == 8
        assert lat.coords.shape[1] == 4 and lat.coords.dtype == torch.int32
        assert int(b["num_tokens"].sum()) == lat.feats.shape[0]
        assert lat.feats.shape[0] <= 100 or len(b["keys"]) == 1
        assert b["ss"].shape == (len(b["keys"]), 8, 4, 4, 4)
        assert b["image"].shape == (len(b["keys"]), 3, 16, 16)
        assert all(int(k[1:]) >= 2 for k in b["keys"])  # min_score filter


def test_unknown_and_missing_arguments_fail_clearly(tmp_path):
    with pytest.raises(ValueError, match="exactly one of path"):
        LatentDataModule(latent="x")
    with pytest.raises(ValueError, match="latent=<name>"):
        LatentDataModule(path=str(tmp_path))


def _corrupt(shard, key, field):
    import io
    import tarfile

    with tarfile.open(shard) as t:
        members = [(m, t.extractfile(m).read()) for m in t.getmembers()]
    with tarfile.open(shard, "w") as t:
        for m, data in members:
            if m.name == f"{key}.{field}":
                data = data[: len(data) // 2] + b"\0" * (len(data) - len(data) // 2)
            t.addfile(m, io.BytesIO(data))


def test_lightning_fit_skips_corrupt_sample_and_logs_count(tmp_path):
    import lightning.pytorch as pl

    from trellis2.callbacks import DataStatsLogger
    from trellis2.data.shards import list_shards

    _write_latents(tmp_path, n=8, per_shard=4)
    _corrupt(list_shards(tmp_path, "train")[1], "k005", fmt.latent_field("shape"))

    class Probe(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            self.seen = []

        def training_step(self, batch, batch_idx):
            self.seen += batch["keys"]
            return (self.w * batch["latent"].feats.mean()).sum() + self.w.square().sum()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    dm = LatentDataModule(path=str(tmp_path), latent="shape", max_voxels=60, num_workers=0, val_split=None,
                          batches_per_epoch=20)
    model = Probe()
    trainer = pl.Trainer(max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, callbacks=[DataStatsLogger()])
    trainer.fit(model, datamodule=dm)
    assert trainer.global_step == 20
    assert "k005" not in model.seen
    assert dm.skipped_samples >= 1
    assert float(trainer.callback_metrics["data/skipped_samples"]) == dm.skipped_samples
