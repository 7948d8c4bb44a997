from __future__ import annotations

import pytest
import torch

from trellis2.callbacks import EMA
from callback_harness import ParamRecorder, fit, toy_system


def _expected_ema(snapshots, decay, warmup=False):
    ema = [t.clone() for t in snapshots[0]]
    for n, params in enumerate(snapshots[1:]):
        d = min(decay, (1 + n) / (10 + n)) if warmup else decay
        ema = [d * e + (1 - d) * p for e, p in zip(ema, params)]
    return ema


@pytest.mark.parametrize("accumulate", [1, 3])
def test_ema_follows_the_formula_once_per_optimizer_step(accumulate, tmp_path):
    ema, recorder = EMA(decay=0.7, warmup=False), ParamRecorder()
    fit(toy_system(), [recorder, ema], tmp_path, max_steps=5, accumulate_grad_batches=accumulate)
    assert ema.num_updates == 5 and len(recorder.snapshots) == 6
    for got, want in zip(ema._shadow, _expected_ema(recorder.snapshots, 0.7)):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)


def test_ema_warmup_uses_the_smaller_early_decay(tmp_path):
    ema, recorder = EMA(decay=0.9999), ParamRecorder()
    assert [ema.effective_decay(n) for n in (0, 10, 10**6)] == [0.1, 11 / 20, 0.9999]
    fit(toy_system(), [recorder, ema], tmp_path, max_steps=5)
    for got, want in zip(ema._shadow, _expected_ema(recorder.snapshots, 0.9999, warmup=True)):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    # after 5 steps the average has moved most of the way from the start towards the current weights
    start, now = recorder.snapshots[0], recorder.snapshots[-1]
    moved = sum((s - a).norm() for s, a in zip(ema._shadow, start)) / sum((b - a).norm() for b, a in zip(now, start))
    assert moved > 0.5


def test_ema_is_saved_keyed_like_the_state_dict_and_restored(tmp_path):
    system, ema = toy_system(), EMA(decay=0.5)
    trainer = fit(system, [ema], tmp_path, max_steps=3)
    path = tmp_path / "a.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, weights_only=True)
    names = [n for n, p in system.named_parameters()]
    assert list(ckpt["ema_state_dict"]) == names
    for n, value in zip(names, ema._shadow):
        assert torch.equal(ckpt["ema_state_dict"][n], value)
    assert ckpt["ema_state_dict"].keys() <= ckpt["state_dict"].keys()

    restored = EMA(decay=0.5)
    fit(toy_system(), [restored], tmp_path, max_steps=3, ckpt_path=str(path))  # already at step 3: no update
    for a, b in zip(restored._shadow, ema._shadow):
        assert torch.equal(a, b)
    assert restored.num_updates == 3


def test_skipped_steps_do_not_update_the_ema(tmp_path):
    class SkipAll(EMA):
        def on_train_batch_end(self, trainer, pl_module, *args):
            pl_module.last_step_skipped = True
            super().on_train_batch_end(trainer, pl_module, *args)

    ema = SkipAll(decay=0.5)
    system = toy_system()
    initial = [p.detach().clone() for p in system.parameters()]
    fit(system, [ema], tmp_path, max_steps=3)
    assert ema.num_updates == 0
    assert all(torch.equal(a, b) for a, b in zip(ema._shadow, initial))


def test_average_weights_swaps_exactly(tmp_path):
    system, ema = toy_system(), EMA(decay=0.5)
    fit(system, [ema], tmp_path, max_steps=3)
    live = [p.detach().clone() for p in system.parameters()]
    averaged = [s.clone() for s in ema._shadow]
    assert not all(torch.equal(p, a) for p, a in zip(live, averaged))
    with ema.average_weights():
        assert all(torch.equal(p, a) for p, a in zip(system.parameters(), averaged))
    assert all(torch.equal(p, q) for p, q in zip(system.parameters(), live))
    assert all(torch.equal(s, a) for s, a in zip(ema._shadow, averaged))


def test_bad_decay_is_refused():
    with pytest.raises(ValueError, match="decay"):
        EMA(decay=1.0)
