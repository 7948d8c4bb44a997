from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.loggers import Logger
from torch import nn
from torch.utils.data import DataLoader, Dataset

from trellis2.flow import LogitNormalTimesteps, time_grid
from trellis2.registry import MODELS, SYSTEMS, UnknownPluginError
from trellis2.sparse import SparseTensor
from trellis2.systems.flow import FlowInputs, FlowMatchingSystem

DIM, L, C = 4, 2, 3


@MODELS.register("test_flow_denoiser", override=True)
class ToyDenoiser(nn.Module):
    """Velocity model of (x [B, DIM] or a SparseTensor with DIM channels, t, cond [B, L, C])."""

    def __init__(self, dim: int = DIM, cond_dim: int = C, width: int = 16):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim + cond_dim + 1, width), nn.SiLU(), nn.Linear(width, dim))
        self.seen_conds: list[torch.Tensor] = []

    def forward(self, x, t, cond):
        self.seen_conds.append(cond.detach().clone())
        c = cond.mean(dim=1)
        if isinstance(x, SparseTensor):
            idx = x.batch_index
            return x.replace(self.net(torch.cat([x.feats, c[idx], t[idx].unsqueeze(1) / 1000], dim=1)))
        return self.net(torch.cat([x, c, t.unsqueeze(1) / 1000], dim=1))


MODEL = {"name": "test_flow_denoiser"}


class Pairs(Dataset):
    def __init__(self, n: int = 256):
        g = torch.Generator().manual_seed(0)
        self.x0 = torch.randn(n, DIM, generator=g) * 0.5 + 1.0
        self.cond = torch.randn(n, L, C, generator=g)

    def __len__(self):
        return len(self.x0)

    def __getitem__(self, i):
        return {"x0": self.x0[i], "cond": self.cond[i]}


class RecordingLogger(Logger):
    def __init__(self):
        super().__init__()
        self.records: list[tuple[int, dict[str, float]]] = []

    @property
    def name(self):
        return "recording"

    @property
    def version(self):
        return 0

    def log_hyperparams(self, params: Any, *args, **kwargs) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        self.records.append((step, dict(metrics)))


def _system(**kwargs) -> FlowMatchingSystem:
    torch.manual_seed(0)
    return FlowMatchingSystem(model=dict(MODEL), **kwargs)


def _fit(system, tmp_path, steps=2, batch_size=64):
    logger = RecordingLogger()
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=steps, logger=logger, log_every_n_steps=1,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                         limit_train_batches=steps, limit_val_batches=1, num_sanity_val_steps=0,
                         default_root_dir=tmp_path)
    trainer.fit(system, train_dataloaders=DataLoader(Pairs(), batch_size=batch_size),
                val_dataloaders=DataLoader(Pairs(), batch_size=batch_size))
    return logger


def test_trains_two_steps_and_the_loss_bins_cover_every_bin(tmp_path):
    system = _system(optimizer={"name": "AdamW", "lr": 1e-3})
    before = [p.detach().clone() for p in system.model.parameters()]
    logger = _fit(system, tmp_path)
    assert any(not torch.equal(a, b) for a, b in zip(before, system.model.parameters()))
    steps = [(s, m) for s, m in logger.records if "train/loss" in m]
    assert len(steps) == 2
    bins = {k for _, m in steps for k in m if k.startswith("train/loss_bin_")}
    assert bins == {f"train/loss_bin_{k}" for k in range(10)}
    for _, m in steps:
        vals = [v for k, v in m.items() if k.startswith("train/loss_bin_")]
        assert all(v > 0 for v in vals) and len(vals) >= 5
    val = {k: v for _, m in logger.records for k, v in m.items() if k.startswith("val/")}
    assert "val/loss" in val and len([k for k in val if k.startswith("val/loss_bin_")]) >= 5


def test_bins_partition_the_batch_loss():
    system = _system()
    batch = {"x0": torch.randn(32, DIM), "cond": torch.randn(32, L, C)}
    terms = system.flow_loss(system.flow_inputs(batch), torch.Generator().manual_seed(0), train=True)
    assert terms["per_sample"].shape == (32,) and terms["t"].shape == (32,)
    assert terms["loss"].item() == pytest.approx(terms["per_sample"].mean().item(), rel=1e-6)
    system._train_bins.update(terms["t"], terms["per_sample"])
    sums, counts = system._train_bins.sums, system._train_bins.counts
    assert counts.sum().item() == 32 and sums.sum().item() == pytest.approx(terms["per_sample"].sum().item(), rel=1e-5)


def test_condition_dropout_in_training_only_and_learned_null_is_trained():
    system = _system(p_uncond=1.0, null_condition="learned", cond_shape=[L, C])
    with torch.no_grad():
        system.null_embedding.embedding.fill_(0.5)
    batch = {"x0": torch.randn(8, DIM), "cond": torch.randn(8, L, C)}
    system.model.seen_conds.clear()
    loss = system.flow_loss(system.flow_inputs(batch), torch.Generator().manual_seed(0), train=True)["loss"]
    assert bool((system.model.seen_conds[-1] == 0.5).all())
    loss.backward()
    assert system.null_embedding.embedding.grad.abs().sum() > 0
    assert any(p is system.null_embedding.embedding for p in system.optimizer_parameters())
    system.flow_loss(system.flow_inputs(batch), torch.Generator().manual_seed(0), train=False)
    assert torch.equal(system.model.seen_conds[-1], batch["cond"])  # no dropout in validation
    zeros = _system(p_uncond=1.0)
    zeros.flow_loss(zeros.flow_inputs(batch), torch.Generator().manual_seed(0), train=True)
    assert not zeros.model.seen_conds[-1].any() and zeros.null_embedding is None


def test_timestep_sampler_by_name_and_the_same_draws_for_the_same_seed_and_step():
    system = _system(timestep_sampler={"name": "logit_normal", "mean": 1.0, "std": 1.0})
    assert isinstance(system.timestep_sampler, LogitNormalTimesteps) and system.timestep_sampler.mean == 1.0
    other = _system(timestep_sampler={"name": "logit_normal", "mean": 1.0, "std": 1.0})
    other.load_state_dict(system.state_dict())
    batch = {"x0": torch.randn(16, DIM), "cond": torch.randn(16, L, C)}
    a = system.flow_loss(system.flow_inputs(batch), system.step_generator(torch.device("cpu")), train=True)
    b = other.flow_loss(other.flow_inputs(batch), other.step_generator(torch.device("cpu")), train=True)
    assert torch.equal(a["t"], b["t"]) and torch.equal(a["loss"], b["loss"])


def test_sample_uses_the_configured_sampler_parameters_and_the_null_condition():
    sampler = {"name": "euler", "steps": 6, "guidance_strength": 3.0, "guidance_interval": [0.5, 1.0], "rescale_t": 3.0}
    system = _system(sampler=sampler, null_condition="learned", cond_shape=[L, C]).eval()
    noise, cond = torch.randn(5, DIM), torch.randn(5, L, C)
    system.model.seen_conds.clear()
    out = system.sample(noise, cond)
    guided = sum(0.5 <= t <= 1.0 for t in time_grid(6, 3.0)[:-1])
    assert out.samples.shape == noise.shape and out.timesteps == time_grid(6, 3.0)
    assert out.model_calls == 6 and [c.shape[0] for c in system.model.seen_conds].count(10) == guided
    assert torch.equal(system.model.seen_conds[0][5:], system.null_embedding(5).detach())
    serial = system.sample(noise, cond, batched_cfg=False, steps=4, guidance_strength=1.0)
    assert serial.model_calls == 4
    with pytest.raises(ValueError, match="unknown parameters.*'step'"):
        system.sample(noise, cond, step=3)


def test_sparse_x0_loss_is_the_mean_over_all_tokens_and_channels():
    system = _system()
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 2, 0, 0], [1, 0, 0, 0]], dtype=torch.int32)
    x0 = SparseTensor(torch.randn(4, DIM), coords)
    inputs = FlowInputs(x0, torch.randn(2, L, C))
    terms = system.flow_loss(inputs, torch.Generator().manual_seed(1), train=False)
    # per-sample means weighted by token counts give the token-weighted batch mean
    assert terms["loss"].item() == pytest.approx((terms["per_sample"] * torch.tensor([3.0, 1.0])).sum().item() / 4, rel=1e-5)
    out = system.eval().sample(x0.replace(torch.randn(4, DIM)), inputs.cond, steps=3, guidance_strength=2.0)
    assert isinstance(out.samples, SparseTensor) and out.samples.feats.shape == (4, DIM)


def test_configuration_errors_are_specific():
    assert SYSTEMS.get("flow_matching") is FlowMatchingSystem
    with pytest.raises(ValueError, match="cond_shape"):
        _system(null_condition="learned")
    with pytest.raises(ValueError, match="null_condition"):
        _system(null_condition="learnt")
    with pytest.raises(UnknownPluginError, match="euler"):
        _system(sampler={"name": "rk4"})
    with pytest.raises(ValueError, match="unknown parameters"):
        _system(sampler={"name": "euler", "guidance": 3.0})
    with pytest.raises(UnknownPluginError, match="uniform"):
        _system(timestep_sampler="gaussian")
    with pytest.raises(KeyError, match="x0"):
        _system().flow_inputs({"latent": torch.zeros(1)})


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_loss_and_sampling_on_cuda():
    system = _system(null_condition="learned", cond_shape=[L, C]).cuda()
    batch = {"x0": torch.randn(16, DIM, device="cuda"), "cond": torch.randn(16, L, C, device="cuda")}
    terms = system.flow_loss(system.flow_inputs(batch), system.step_generator(torch.device("cuda")), train=True)
    assert terms["loss"].is_cuda and terms["t"].is_cuda and torch.isfinite(terms["loss"])
    out = system.eval().sample(torch.randn(4, DIM, device="cuda"), batch["cond"][:4], steps=3, guidance_strength=2.0)
    assert out.samples.is_cuda and out.model_calls == 3
