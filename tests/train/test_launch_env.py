from __future__ import annotations

from datetime import datetime

import pytest

from trellis2.train.launch_env import (
    MultiProcessRunIdError,
    env_devices_per_node,
    env_global_rank,
    env_is_rank_zero,
    env_launched_multi_process,
    env_num_nodes,
    env_run_id,
)

TORCHRUN = {"TORCHELASTIC_RUN_ID": "job7", "RANK": "3", "LOCAL_RANK": "1", "WORLD_SIZE": "8", "LOCAL_WORLD_SIZE": "4"}
SLURM = {"SLURM_JOB_ID": "991", "SLURM_PROCID": "5", "SLURM_NTASKS": "8", "SLURM_NNODES": "2", "SLURM_NTASKS_PER_NODE": "4"}


def test_rank_from_each_launcher():
    assert env_global_rank({}) == 0 and env_is_rank_zero({})
    assert env_global_rank(TORCHRUN) == 3
    assert env_global_rank(SLURM) == 5
    assert not env_is_rank_zero({"LOCAL_RANK": "1"})  # a process spawned by Lightning's launcher
    assert not env_is_rank_zero({"NODE_RANK": "1", "LOCAL_RANK": "0"})
    assert env_is_rank_zero({"NODE_RANK": "0", "LOCAL_RANK": "0"})


def test_nodes_and_devices_per_node():
    assert (env_num_nodes(TORCHRUN), env_devices_per_node(TORCHRUN)) == (2, 4)
    assert (env_num_nodes(SLURM), env_devices_per_node(SLURM)) == (2, 4)
    assert env_devices_per_node({**SLURM, "SLURM_NTASKS_PER_NODE": "4(x2)"}) == 4
    assert (env_num_nodes({}), env_devices_per_node({})) == (1, "auto")
    with pytest.raises(ValueError):
        env_num_nodes({"TORCHELASTIC_RUN_ID": "x", "WORLD_SIZE": "6", "LOCAL_WORLD_SIZE": "4"})


def test_run_id_is_shared_by_all_processes_of_a_launch():
    assert env_run_id({"TRELLIS2_RUN_ID": "mine", **SLURM}) == "mine"
    assert env_run_id(SLURM) == "slurm-991"
    assert env_run_id({**SLURM, "SLURM_ARRAY_JOB_ID": "990", "SLURM_ARRAY_TASK_ID": "3"}) == "slurm-990_3"
    assert env_run_id(TORCHRUN) == "torchrun-job7"
    assert env_run_id({}, now=datetime(2025, 1, 2, 3, 4, 5)) == "2025-01-02_03-04-05"


def test_multi_process_launch_without_a_run_id_is_an_error():
    static_torchrun = {**TORCHRUN, "TORCHELASTIC_RUN_ID": "none"}
    assert env_launched_multi_process(static_torchrun)
    with pytest.raises(MultiProcessRunIdError, match="rdzv-id"):
        env_run_id(static_torchrun)
    single = {"TORCHELASTIC_RUN_ID": "none", "RANK": "0", "LOCAL_RANK": "0", "WORLD_SIZE": "1"}
    assert not env_launched_multi_process(single)
    env_run_id(single)
