"""A tiny conditional flow trained end to end with the flow core: 2-D mixture of 8 Gaussians, the class
(one-hot, [B, 1, 8]) as the condition, official CFG dropout (zeros) and uniform timesteps."""

from __future__ import annotations

import math
import time

import torch
from torch import nn

from trellis2.flow import (
    EulerSampler,
    UniformTimesteps,
    cfg_dropout,
    diffuse,
    null_condition_like,
    velocity_target,
)

NUM_MODES, RADIUS, MODE_STD = 8, 2.0, 0.15
MODES = torch.stack([torch.tensor([math.cos(a), math.sin(a)]) * RADIUS
                     for a in (2 * math.pi * k / NUM_MODES for k in range(NUM_MODES))])


class MixtureVelocity(nn.Module):
    def __init__(self, width: int = 64):
        super().__init__()
        self.cond_embed = nn.Linear(NUM_MODES, width)  # a class embedding of the one-hot condition
        self.inp = nn.Linear(3, width)
        self.net = nn.Sequential(nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                 nn.Linear(width, 2))

    def forward(self, x, t_scaled, cond):
        h = self.inp(torch.cat([x, t_scaled.unsqueeze(1) / 1000.0], dim=1)) + self.cond_embed(cond[:, 0])
        return self.net(h)


def _data(n: int, g: torch.Generator):
    labels = torch.randint(0, NUM_MODES, (n,), generator=g)
    x0 = MODES[labels] + MODE_STD * torch.randn(n, 2, generator=g)
    return x0, nn.functional.one_hot(labels, NUM_MODES).float().unsqueeze(1), labels


def _train(steps: int = 400, batch: int = 256) -> MixtureVelocity:
    torch.manual_seed(0)
    model = MixtureVelocity()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(1)
    timesteps = UniformTimesteps()
    for _ in range(steps):
        x0, cond, _ = _data(batch, g)
        t = timesteps(batch, generator=g)
        eps = torch.randn(x0.shape, generator=g)
        cond, _ = cfg_dropout(cond, generator=g)
        loss = (model(diffuse(x0, t, eps), 1000 * t, cond) - velocity_target(x0, eps)).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return model.eval()


def _nearest_mode(x: torch.Tensor) -> torch.Tensor:
    return torch.cdist(x, MODES).argmin(dim=1)


def test_guided_samples_land_on_their_class_and_unconditional_samples_cover_all_modes(one_torch_thread):
    start = time.perf_counter()
    model = _train()
    train_s = time.perf_counter() - start
    g = torch.Generator().manual_seed(2)
    n_per = 100
    labels = torch.arange(NUM_MODES).repeat_interleave(n_per)
    cond = nn.functional.one_hot(labels, NUM_MODES).float().unsqueeze(1)
    noise = torch.randn(len(labels), 2, generator=g)
    sampler = EulerSampler()
    guided = sampler.sample(model, noise, cond, null_condition_like(cond), steps=50, guidance_strength=3.0).samples
    hit = (_nearest_mode(guided) == labels).float().mean().item()
    null = null_condition_like(cond)
    uncond = sampler.sample(model, noise, null, steps=50).samples
    dist, mode = torch.cdist(uncond, MODES).min(dim=1)
    close = dist < 4 * MODE_STD
    share = torch.bincount(mode[close], minlength=NUM_MODES).float() / len(labels)
    near = close.float().mean().item()
    print(f"\n8-Gaussian toy flow: trained 400 steps in {train_s:.1f} s; w=3: {hit:.1%} of samples nearest their "
          f"class mode; unconditional: {near:.1%} within 4 std of a mode, "
          f"per-mode shares of those {[round(v, 3) for v in share.tolist()]}")
    assert hit >= 0.95
    assert bool((share > 0.03).all())  # every mode is reached (uniform would be 1/8 of the close ones)
