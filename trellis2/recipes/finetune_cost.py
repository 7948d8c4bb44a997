"""What fine-tuning a flow DiT costs, full against LoRA, measured side by side (``tools/bench_finetune.py``).

:func:`finetune_cost` trains one configuration a few optimiser steps on random sparse latents and image tokens,
the way a ``finetune=`` run does (AdamW over the trainable parameters only, gradient clipping over them, an EMA
copy of them) and reports the trainable parameters, the optimiser state's bytes, the bytes of a checkpoint of
what such a run saves (full: every weight, optimiser and EMA; LoRA: the adapters, their optimiser state and
EMA), the step time and the process's peak resident memory; :func:`isolated_costs` runs each configuration in
a fresh process, so the peak memory is its own. :func:`trainable_counts` counts the trainable parameters of the
paper-size flows per LoRA rank and target set, on the meta device (no memory, no weights).
"""

from __future__ import annotations

import io
import multiprocessing as mp
import resource
import time
from typing import Any, Sequence

import torch

from trellis2.models import build
from trellis2.models.adapters import add_lora
from trellis2.models.finetune import check_finetune

__all__ = ["METHODS", "finetune_cost", "isolated_costs", "trainable_counts", "COND_TOKENS"]

METHODS = {"full": None, "lora_r8": 8, "lora_r32": 32}
"""Configuration name → LoRA rank (None: full fine-tuning)."""
COND_TOKENS = 1029  # DINOv3 tokens of a 512 px image


def _lora_spec(rank: int, targets: Sequence[str]) -> dict[str, Any]:
    """The checked ``finetune=lora`` config of a rank and targets (names or groups), alpha = rank."""
    return check_finetune({"mode": "lora", "rank": int(rank), "alpha": int(rank), "dropout": 0.0,
                           "targets": list(targets)})


def _sparse_latents(tokens: int, channels: int, grid: int, gen: torch.Generator):
    from trellis2.sparse import SparseTensor

    idx = torch.randperm(grid ** 3, generator=gen)[:tokens].sort().values
    coords = torch.stack([torch.zeros_like(idx), idx // grid ** 2, idx // grid % grid, idx % grid], 1).int()
    return SparseTensor(torch.randn(tokens, channels, generator=gen), coords)


def finetune_cost(method: str, *, model: str = "shape_flow", preset: str = "small", tokens: int = 1024,
                  steps: int = 3, targets: Sequence[str] = ("attention",), threads: int = 1, seed: int = 0
                  ) -> dict[str, Any]:
    """One configuration of :data:`METHODS` (module docstring); ``steps`` timed steps after one warm-up."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    net = build(model, preset=preset).train()
    with torch.no_grad():  # non-degenerate weights: the official init zeroes the head
        net.out_layer.weight.normal_(std=0.02)
        net.adaLN_modulation[1].weight.normal_(std=0.02)
    rank = METHODS[method]
    if rank is not None:
        add_lora(net, _lora_spec(rank, targets))
    named = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
    params = [p for _, p in named]
    optimizer = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), weight_decay=0.01)
    ema = {n: p.detach().clone() for n, p in named}
    gen = torch.Generator().manual_seed(seed + 1)
    x = _sparse_latents(int(tokens), net.in_channels, 64, gen)
    t = torch.rand(1, generator=gen) * 1000
    cond = torch.randn(1, COND_TOKENS, net.cond_channels, generator=gen)
    times = []
    for i in range(int(steps) + 1):
        t0 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        out = net(x, t, cond)
        loss = (out if isinstance(out, torch.Tensor) else out.feats).float().square().mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        with torch.no_grad():
            for n, p in named:
                ema[n].lerp_(p.detach(), 0.001)
        if i:  # the first step warms up
            times.append(time.perf_counter() - t0)
    state_bytes = sum(v.numel() * v.element_size() for st in optimizer.state.values() for v in st.values()
                      if torch.is_tensor(v))
    saved = {"state_dict": dict(named) if rank is not None else net.state_dict(), "optimizer": optimizer.state_dict(),
             "ema": ema}
    buf = io.BytesIO()
    torch.save(saved, buf)
    return {"method": method, "model": model, "preset": preset, "tokens": int(tokens), "targets": list(targets),
            "trainable": sum(p.numel() for p in params), "total": sum(p.numel() for p in net.parameters()),
            "optimizer_state_bytes": int(state_bytes), "checkpoint_bytes": len(buf.getvalue()),
            "step_s": min(times), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "threads": torch.get_num_threads()}


def _run(kwargs: dict) -> dict:
    return finetune_cost(**kwargs)


def isolated_costs(methods: Sequence[str] = tuple(METHODS), **kwargs: Any) -> list[dict[str, Any]]:
    """:func:`finetune_cost` of each method, each in a fresh (spawned) process: its own peak memory."""
    ctx = mp.get_context("spawn")
    rows = []
    for method in methods:
        with ctx.Pool(1) as pool:
            rows.append(pool.apply(_run, ({"method": method, **kwargs},)))
    return rows


def trainable_counts(model: str = "shape_flow", preset: str = "paper", ranks: Sequence[int] = (8, 16, 32, 64),
                     target_sets: Sequence[Sequence[str]] = (("attention",), ("attention", "mlp"),
                                                             ("attention", "mlp", "adaln"))) -> dict[str, Any]:
    """Total and trainable parameters of ``model`` at ``preset`` per LoRA rank and target set (meta device)."""
    with torch.device("meta"):
        total = sum(p.numel() for p in build(model, preset=preset).parameters())
        rows = []
        for target_set in target_sets:
            for rank in ranks:
                net = build(model, preset=preset)
                add_lora(net, _lora_spec(rank, target_set))
                # by name: meta tensors share one address, so add_lora's own bookkeeping cannot tell them apart
                rows.append({"targets": list(target_set), "rank": int(rank),
                             "trainable": sum(p.numel() for n, p in net.named_parameters() if ".lora_" in n)})
    return {"model": model, "preset": preset, "total": total, "rows": rows}
