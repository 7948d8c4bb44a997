"""What the process launcher (torchrun, SLURM ``srun``, Lightning's own launcher) tells a process through
its environment, read *before* any process group exists.

Hydra composes the config and picks the run directory before Lightning initialises distributed training,
so the run directory and "am I rank 0?" must come from environment variables alone.
"""

from __future__ import annotations

import os
from datetime import datetime
from typing import Mapping, Optional

__all__ = [
    "MultiProcessRunIdError",
    "env_global_rank",
    "env_is_rank_zero",
    "env_launched_multi_process",
    "env_num_nodes",
    "env_devices_per_node",
    "env_run_id",
]


class MultiProcessRunIdError(RuntimeError):
    """A multi-process launch without a shared run id: every node would invent its own output dir."""


def _env(environ: Optional[Mapping[str, str]]) -> Mapping[str, str]:
    return os.environ if environ is None else environ


def _int(environ: Mapping[str, str], key: str) -> Optional[int]:
    value = environ.get(key)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        return None


def env_global_rank(environ: Optional[Mapping[str, str]] = None) -> int:
    """Global rank as announced by the launcher; 0 when nothing is set.

    torchrun sets ``RANK``; ``srun`` sets ``SLURM_PROCID``; Lightning's subprocess launcher sets
    ``NODE_RANK`` and ``LOCAL_RANK`` on the processes it spawns (the parent has neither), but not the
    processes per node, so for it only "zero or not" is exact — which is all the spine needs.
    """
    env = _env(environ)
    for key in ("RANK", "SLURM_PROCID"):
        rank = _int(env, key)
        if rank is not None:
            return rank
    local_rank = _int(env, "LOCAL_RANK") or 0
    node_rank = _int(env, "NODE_RANK") or _int(env, "GROUP_RANK") or 0
    local_world = _int(env, "LOCAL_WORLD_SIZE") or 1
    return node_rank * local_world + local_rank if node_rank else local_rank


def env_is_rank_zero(environ: Optional[Mapping[str, str]] = None) -> bool:
    return env_global_rank(environ) == 0


def env_launched_multi_process(environ: Optional[Mapping[str, str]] = None) -> bool:
    """True when an external launcher started several processes (or nodes) for this run."""
    env = _env(environ)
    return (
        (_int(env, "WORLD_SIZE") or 1) > 1
        or (_int(env, "SLURM_NTASKS") or 1) > 1
        or (_int(env, "NODE_RANK") or 0) > 0
    )


def env_num_nodes(environ: Optional[Mapping[str, str]] = None) -> int:
    """Number of nodes of this launch: torchrun (``WORLD_SIZE / LOCAL_WORLD_SIZE``), SLURM, or 1."""
    env = _env(environ)
    world, local_world = _int(env, "WORLD_SIZE"), _int(env, "LOCAL_WORLD_SIZE")
    if "TORCHELASTIC_RUN_ID" in env and world and local_world:
        if world % local_world:
            raise ValueError(f"WORLD_SIZE={world} is not a multiple of LOCAL_WORLD_SIZE={local_world}")
        return world // local_world
    nnodes = _int(env, "SLURM_NNODES") or _int(env, "SLURM_JOB_NUM_NODES")
    return nnodes or 1


def env_devices_per_node(environ: Optional[Mapping[str, str]] = None, default: str | int = "auto") -> str | int:
    """Processes per node of this launch (torchrun ``LOCAL_WORLD_SIZE``, SLURM tasks per node)."""
    env = _env(environ)
    if "TORCHELASTIC_RUN_ID" in env and _int(env, "LOCAL_WORLD_SIZE"):
        return _int(env, "LOCAL_WORLD_SIZE")  # type: ignore[return-value]
    per_node = env.get("SLURM_NTASKS_PER_NODE")
    if per_node:
        # SLURM writes heterogeneous layouts as "4(x2),2"; a homogeneous one is a plain number
        head = per_node.split("(")[0].split(",")[0]
        if head.isdigit():
            return int(head)
    ntasks, nnodes = _int(env, "SLURM_NTASKS"), _int(env, "SLURM_NNODES")
    if ntasks and nnodes and ntasks % nnodes == 0:
        return ntasks // nnodes
    return default


def env_run_id(environ: Optional[Mapping[str, str]] = None, now: Optional[datetime] = None) -> str:
    """A run id that every process of one launch agrees on, used to pin the output directory.

    Order: ``TRELLIS2_RUN_ID``; the SLURM job (``<array job>_<task>`` for arrays; a requeued job keeps
    its id, so it finds its own checkpoints); torchrun's ``--rdzv-id``; otherwise a timestamp — which is
    only safe for a single process, so a multi-process launch without an id is an error.
    """
    env = _env(environ)
    explicit = env.get("TRELLIS2_RUN_ID")
    if explicit:
        return explicit
    array_job, array_task = env.get("SLURM_ARRAY_JOB_ID"), env.get("SLURM_ARRAY_TASK_ID")
    if array_job and array_task:
        return f"slurm-{array_job}_{array_task}"
    if env.get("SLURM_JOB_ID"):
        return f"slurm-{env['SLURM_JOB_ID']}"
    rdzv_id = env.get("TORCHELASTIC_RUN_ID")
    if rdzv_id and rdzv_id != "none":
        return f"torchrun-{rdzv_id}"
    if env_launched_multi_process(env):
        raise MultiProcessRunIdError(
            "several processes were launched but they share no run id, so each would pick its own output "
            "directory. Pass one of: torchrun --rdzv-id=ID, TRELLIS2_RUN_ID=ID, or hydra.run.dir=PATH"
        )
    return (now or datetime.now()).strftime("%Y-%m-%d_%H-%M-%S")
