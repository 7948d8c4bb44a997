from __future__ import annotations

import math

import pytest
import torch

from trellis2.callbacks import EMA, NonFiniteTrainingError, SkipNonFinite
from trellis2.recipes.toy_regression import ToyRegressionSystem
from callback_harness import MODEL, ParamRecorder, fit, toy_system


class NaNAtSteps(ToyRegressionSystem):
    def __init__(self, *args, nan_steps=(), **kwargs):
        super().__init__(*args, **kwargs)
        self.nan_steps = set(nan_steps)

    def training_step(self, batch, batch_idx):
        loss = super().training_step(batch, batch_idx)
        return loss * float("nan") if self.global_step in self.nan_steps else loss


class OptimizerStateRecorder(ParamRecorder):
    def __init__(self):
        super().__init__()
        self.moments = []

    def on_train_batch_end(self, trainer, pl_module, *args):
        super().on_train_batch_end(trainer, pl_module, *args)
        state = trainer.optimizers[0].state
        self.moments.append([state[p]["exp_avg"].clone() if p in state else None for p in pl_module.parameters()])


def test_a_nan_step_leaves_weights_moments_and_ema_unchanged(tmp_path):
    torch.manual_seed(0)
    system = NaNAtSteps(model=dict(MODEL), nan_steps={2}, optimizer={"name": "AdamW", "lr": 1e-2})
    guard, recorder, ema = SkipNonFinite(max_consecutive=3), OptimizerStateRecorder(), EMA(decay=0.5)
    fit(system, [guard, recorder, ema], tmp_path, max_steps=5)
    snaps, moments = recorder.snapshots, recorder.moments
    assert guard.skipped == 1 and guard.consecutive == 0
    assert all(torch.equal(a, b) for a, b in zip(snaps[2], snaps[3]))  # step index 2 was skipped
    assert not all(torch.equal(a, b) for a, b in zip(snaps[3], snaps[4]))  # training went on
    assert all(torch.equal(a, b) for a, b in zip(moments[1], moments[2]))  # Adam moments untouched
    assert ema.num_updates == 4
    assert all(torch.isfinite(p).all() for p in system.parameters())


def test_too_many_consecutive_non_finite_steps_abort(tmp_path):
    torch.manual_seed(0)
    system = NaNAtSteps(model=dict(MODEL), nan_steps=set(range(10)))
    with pytest.raises(NonFiniteTrainingError, match="3 consecutive"):
        fit(system, [SkipNonFinite(max_consecutive=3)], tmp_path, max_steps=10)


def test_fp16_overflow_skips_the_step_and_halves_the_loss_scale(tmp_path):
    """Official property: an fp16 overflow step leaves the weights unchanged and lowers log2(scale) by 1."""
    from lightning.pytorch.plugins.precision import MixedPrecision

    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**40, growth_interval=1000)
    guard, recorder = SkipNonFinite(max_consecutive=100), ParamRecorder()
    scales = []

    class ScaleRecorder(ParamRecorder):
        def on_train_batch_end(self, trainer, pl_module, *args):
            scales.append(math.log2(scaler.get_scale()))

    fit(toy_system(), [guard, recorder, ScaleRecorder()], tmp_path, max_steps=30,
        plugins=[MixedPrecision("16-mixed", device="cpu", scaler=scaler)])
    assert guard.skipped >= 2  # 2^40 overflows fp16 for a while
    log2 = [40.0] + scales
    for step in range(30):
        unchanged = all(torch.equal(a, b) for a, b in zip(recorder.snapshots[step], recorder.snapshots[step + 1]))
        if log2[step + 1] == log2[step] - 1:
            assert unchanged, f"step {step} overflowed but changed the weights"
        else:
            assert log2[step + 1] == log2[step] and not unchanged
    assert sum(1 for a, b in zip(log2, log2[1:]) if b == a - 1) == guard.skipped


def test_collapsed_loss_scale_aborts(tmp_path):
    from lightning.pytorch.plugins.precision import MixedPrecision

    scaler = torch.amp.GradScaler("cpu", init_scale=0.5)
    with pytest.raises(NonFiniteTrainingError, match="loss scale"):
        fit(toy_system(), [SkipNonFinite()], tmp_path, max_steps=2,
            plugins=[MixedPrecision("16-mixed", device="cpu", scaler=scaler)])
