"""The reconstruction_metrics callback on a tiny system whose reconstructions are known spheres."""

from __future__ import annotations

import lightning.pytorch as pl
import pytest
import torch
import trimesh

from trellis2.callbacks import ReconstructionMetrics
from trellis2.registry import CALLBACKS


def _sphere(radius: float):
    m = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces)


class SphereSystem(pl.LightningModule):
    """Reconstructs sample ``k`` (a sphere of radius r_k) as a sphere of radius r_k + delta."""

    def __init__(self, delta: float):
        super().__init__()
        self.delta = delta
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.reconstructed_keys: list[list[str]] = []

    def training_step(self, batch, batch_idx):
        return (self.w - 1.0).pow(2).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def reconstruct(self, batch, max_samples):
        keys = batch["keys"][:max_samples]
        self.reconstructed_keys.append(list(keys))
        out = []
        for key, gt in zip(keys, batch["meshes"]):
            v, f = _sphere(float(key) + self.delta)
            out.append({"key": key, "vertices": v, "faces": f, "gt_vertices": gt["vertices"], "gt_faces": gt["faces"]})
        return out


def _collate(items):
    return {"keys": [k for k, _ in items], "meshes": [m for _, m in items]}


class SphereData(pl.LightningDataModule):
    def __init__(self):
        super().__init__()
        radii = ["0.3", "0.35", "0.4"]
        self.val = [(r, dict(zip(("vertices", "faces"), _sphere(float(r))))) for r in radii]

    def train_dataloader(self):
        return torch.utils.data.DataLoader([0.0] * 8, batch_size=1)

    def val_dataloader(self):
        return torch.utils.data.DataLoader(self.val, batch_size=2, collate_fn=_collate)


@pytest.mark.slow
def test_callback_logs_the_protocol_metrics_on_a_fixed_subset(tmp_path):
    delta = 0.01
    cb = CALLBACKS.get("reconstruction_metrics")(
        every_n_steps=2, num_samples=3,
        metric_args={"mesh_distance": {"n_points": 20_000}, "outer_chamfer": {"n_points": 20_000, "resolution": 32},
                     "normal_maps": {"resolution": 64, "lpips": "off"}},
    )
    assert isinstance(cb, ReconstructionMetrics)
    system = SphereSystem(delta)
    trainer = pl.Trainer(max_steps=4, accelerator="cpu", logger=pl.loggers.CSVLogger(tmp_path), callbacks=[cb],
                         limit_val_batches=0, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False)
    trainer.fit(system, datamodule=SphereData())
    # evaluated at steps 2 and 4, on the same 3 samples each time
    assert system.reconstructed_keys == [["0.3", "0.35"], ["0.4"]] * 2
    res = cb.last_results
    assert res["eval/md"] == pytest.approx(delta**2 * 1e6, rel=0.02)
    assert res["eval/md_f1"] == 0.0
    # 20 k outer points leave a sampling-noise floor on top of δ² (it only adds)
    assert 0.95 * delta**2 * 1e6 < res["eval/cd"] < 1.5 * delta**2 * 1e6
    assert 10 < res["eval/normal_psnr"] < 60
    assert cb.last_grid.shape == (2 * 64, 4 * 64, 3)
    logged = "".join(p.read_text() for p in tmp_path.rglob("metrics.csv"))
    assert "eval/md" in logged and "eval/normal_psnr" in logged


def test_callback_rejects_unknown_metrics_and_systems_without_reconstruct():
    with pytest.raises(ValueError, match="unknown metrics.*mesh_distance"):
        ReconstructionMetrics(metrics=["nope"])
    cb = ReconstructionMetrics(every_n_steps=1, metrics=["mesh_distance"])

    class NoReconstruct(pl.LightningModule):
        pass

    class FakeTrainer:
        global_step = 1

    with pytest.raises(TypeError, match="reconstruct"):
        cb.evaluate(FakeTrainer(), NoReconstruct())


class MaterialSystem(pl.LightningModule):
    """Decodes the ground-truth voxel attributes with the base colour's red channel shifted by 0.1."""

    resolution = 16

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def reconstruct(self, batch, max_samples):
        ax = torch.arange(self.resolution)
        coords = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
        gt_attrs = torch.tensor([0.2, 0.5, 0.7, 0.3, 0.6, 1.0]).expand(len(coords), 6).clone()
        attrs = gt_attrs.clone()
        attrs[:, 0] += 0.1
        out = []
        for key, gt in zip(batch["keys"][:max_samples], batch["meshes"]):
            out.append({"key": key, "coords": coords, "attrs": attrs, "gt_attrs": gt_attrs,
                        "gt_vertices": gt["vertices"], "gt_faces": gt["faces"]})
        return out


def test_material_reconstructions_feed_material_maps():
    from types import SimpleNamespace

    data = SphereData()
    cb = ReconstructionMetrics(every_n_steps=1, num_samples=1, metrics=["material_maps"],
                               metric_args={"material_maps": {"lpips": "off", "image_size": 48}})
    trainer = SimpleNamespace(global_step=1, val_dataloaders=data.val_dataloader(), datamodule=None,
                              callback_metrics={}, loggers=[], is_global_zero=True)
    res = cb.evaluate(trainer, MaterialSystem())
    assert res["eval/mra_psnr"] == 100.0  # metallic, roughness, alpha decoded exactly
    # only red is off by 0.1 on the covered pixels: PSNR = 10·log10(1 / (0.01 · coverage / 3))
    assert 20 < res["eval/base_color_psnr"] < 40
    assert trainer.callback_metrics["eval/base_color_psnr"] == pytest.approx(res["eval/base_color_psnr"])


class LearningSphereSystem(SphereSystem):
    """Its reconstructions' error shrinks with each optimizer step: ``delta = 0.05 / (1 + step)``."""

    def reconstruct(self, batch, max_samples):
        self.delta = 0.05 / (1 + self.trainer.global_step)
        return super().reconstruct(batch, max_samples)


def test_at_train_start_measures_the_initial_weights_for_the_summary(tmp_path):
    cb = ReconstructionMetrics(every_n_steps=100, num_samples=2, metrics=["mesh_distance"],
                               metric_args={"mesh_distance": {"n_points": 5_000}}, at_train_start=True,
                               at_train_end=True, log_images=False)
    system = LearningSphereSystem(0.0)
    trainer = pl.Trainer(max_steps=3, accelerator="cpu", logger=False, callbacks=[cb], limit_val_batches=0,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(system, datamodule=SphereData())
    summary = cb.summary()
    before, after = summary["eval_at_start"]["eval/md"], summary["eval"]["eval/md"]
    assert before == pytest.approx(0.05**2 * 1e6, rel=0.05)   # step 0
    assert after == pytest.approx(0.0125**2 * 1e6, rel=0.05)  # step 3
    assert system.reconstructed_keys == [["0.3", "0.35"]] * 2  # once before, once at the end
