"""``trellis2.train.fsdp.full_optimizer_state`` on two CPU processes over gloo: the full AdamW state it
gathers equals the ranks' own shards put together, moment by moment (on a CPU, FSDP's gather with
``offload_to_cpu`` returned ``exp_avg`` overwritten by ``exp_avg_sq``)."""

from __future__ import annotations

import os

import torch
import torch.multiprocessing as mp
from torch import nn
from torch.distributed.fsdp import FullyShardedDataParallel
from torch.distributed.fsdp.wrap import ModuleWrapPolicy

from trellis2.callbacks.fsdp import clean_name
from trellis2.train.fsdp import full_optimizer_state


def _worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)  # the same initial weights on both ranks
        model = nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 3))  # odd sizes: uneven shards
        shapes = {n: tuple(p.shape) for n, p in model.named_parameters()}
        model = FullyShardedDataParallel(model, device_id=torch.device("cpu"), use_orig_params=True,
                                         auto_wrap_policy=ModuleWrapPolicy({nn.Linear}))
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, betas=(0.9, 0.95))
        gen = torch.Generator().manual_seed(rank)
        for _ in range(2):
            x = torch.randn(4, 5, generator=gen)
            model(x).pow(2).mean().backward()
            optimizer.step()
            optimizer.zero_grad()
        own = {clean_name(n): {k: optimizer.state[p][k].clone() for k in ("exp_avg", "exp_avg_sq")}
               for n, p in model.named_parameters() if p in optimizer.state}
        names = [clean_name(n) for n, _ in model.named_parameters()]
        full = full_optimizer_state(model, optimizer, rank)
        torch.save({"own": own, "names": names, "shapes": shapes, "full": full}, os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        torch.distributed.destroy_process_group()


def test_full_optimizer_state_holds_each_moment_of_every_rank(tmp_path):
    world = 2
    mp.start_processes(_worker, args=(world, str(tmp_path / "init"), str(tmp_path)), nprocs=world,
                       start_method="fork", join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(world)]
    assert ranks[1]["full"] == {}  # rank 0 only
    full, names = ranks[0]["full"], ranks[0]["names"]
    assert sorted(full["state"]) == list(range(len(names))) == full["param_groups"][0]["params"]
    for i, name in enumerate(names):
        state = full["state"][i]
        assert not torch.equal(state["exp_avg"], state["exp_avg_sq"]), name
        for key in ("exp_avg", "exp_avg_sq"):
            # the shards of a parameter (its flattened elements, in rank order) make up the full tensor
            shards = torch.cat([r["own"][name][key] for r in ranks if name in r["own"]])
            torch.testing.assert_close(state[key].flatten(), shards, rtol=0, atol=0, msg=f"{name} {key}")
            assert tuple(state[key].shape) == ranks[0]["shapes"][name]  # the parameter's own shape
