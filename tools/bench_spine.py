"""Cost of the training spine's per-step utilities, side by side with the official-style alternative.

Rows: EMA update (official per-tensor ``mul_/add_`` loop vs the fused ``_foreach_lerp_`` used by the
``ema`` callback), the adaptive clipper (norm + clip + percentile), the non-finite check, and a whole
Lightning step of a toy model without and with all spine callbacks.

    python tools/bench_spine.py --threads 2 --tensors 200 --width 256
"""

from __future__ import annotations

import argparse
import time

from trellis2.cli import run_main


def _timeit(fn, repeats: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--tensors", type=int, default=200, help="parameter tensors in the EMA/clip rows")
    parser.add_argument("--width", type=int, default=256, help="each tensor is width x width")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--steps", type=int, default=40, help="steps of the whole-step rows")
    args = parser.parse_args(argv)

    import lightning.pytorch as pl  # after the arguments: --help answers without loading Lightning and torch
    import torch
    from tqdm import tqdm

    from trellis2.callbacks import EMA, AdaptiveGradClip, SkipNonFinite, Throughput
    from trellis2.recipes.synthetic_vectors import SyntheticVectorsDataModule
    from trellis2.recipes.toy_regression import ToyRegressionSystem

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # repeated EMA/clip updates of the same tensors must not drift into denormals
    params = [torch.randn(args.width, args.width) for _ in range(args.tensors)]
    for p in params:
        p.grad = torch.randn_like(p)
    shadow = [p.clone() for p in params]
    decay = 0.9999

    def ema_loop():
        for s, p in zip(shadow, params):
            s.mul_(decay).add_(p, alpha=1 - decay)

    def ema_foreach():
        torch._foreach_lerp_(shadow, params, 1 - decay)

    # a threshold above the norm: the clip still rescales (by 1.0) but the gradients stay the same every repeat
    clipper = AdaptiveGradClip(max_norm=1e12, buffer_size=1000)
    for n in torch.rand(1000).tolist():
        clipper.record(n)

    rows = []
    n_params = args.tensors * args.width**2
    rows.append((f"EMA update, per-tensor loop (official), {n_params / 1e6:.1f} M params", _timeit(ema_loop, args.repeats)))
    rows.append(("EMA update, _foreach_lerp_ (ema callback)", _timeit(ema_foreach, args.repeats)))
    rows.append(("adaptive clip: norm + clip + p95 of 1000", _timeit(lambda: clipper.clip(params), args.repeats)))
    rows.append(("non-finite check (skip_non_finite)", _timeit(lambda: SkipNonFinite.gradients_finite([p.grad for p in params]), args.repeats)))

    def whole_step(callbacks) -> float:
        torch.manual_seed(0)
        system = ToyRegressionSystem(model={"name": "toy_mlp", "in_dim": 64, "out_dim": 16, "width": 256, "depth": 4})
        timer = _StepTimer()
        trainer = pl.Trainer(accelerator="cpu", max_steps=args.steps, logger=False, enable_checkpointing=False,
                             enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                             callbacks=[*callbacks, timer], use_distributed_sampler=False)
        trainer.fit(system, datamodule=SyntheticVectorsDataModule(in_dim=64, out_dim=16, num_train=4096, batch_size=64))
        return timer.mean()

    class _StepTimer(pl.Callback):
        def __init__(self):
            self.times, self._t = [], None

        def on_train_batch_start(self, *a):
            self._t = time.perf_counter()

        def on_train_batch_end(self, *a):
            self.times.append(time.perf_counter() - self._t)

        def mean(self):
            kept = self.times[5:]  # skip warm-up
            return sum(kept) / len(kept)

    for label, make in tqdm(
        [("toy step (4 blocks, width 256), no spine callbacks", lambda: []),
         ("toy step, + ema + grad_clip + skip_non_finite + throughput",
          lambda: [EMA(), AdaptiveGradClip(), SkipNonFinite(), Throughput(log_every_n_steps=10)])],
        desc="whole steps", leave=False,
    ):
        rows.append((label, whole_step(make())))

    width = max(len(r[0]) for r in rows)
    print(f"threads={args.threads}")
    print(f"{'case':<{width}}  {'ms':>9}  {'ratio':>6}")
    base = {0: rows[0][1], 1: rows[0][1], 4: rows[4][1], 5: rows[4][1]}
    for i, (label, seconds) in enumerate(rows):
        ratio = f"{seconds / base[i]:.2f}" if i in base else ""
        print(f"{label:<{width}}  {seconds * 1e3:9.3f}  {ratio:>6}")
    return 0


if __name__ == "__main__":
    run_main(main)
