"""CPU model name and measured matmul rate."""

from __future__ import annotations

import math
import platform
import time

import pytest
import torch

from trellis2.utils.cpu import cpu_model, matmul_gflops


def test_cpu_model_reads_the_first_model_name_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13 64-Core Processor\n\n"
        "processor\t: 1\nmodel name\t: something else\n"
    )
    assert cpu_model(info) == "AMD EPYC 7B13 64-Core Processor"


def test_cpu_model_falls_back_without_a_model_name(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t:   \nBogoMIPS\t: 50.00\n")  # empty value: ignored
    expected = platform.processor() or platform.machine() or "unknown CPU"
    assert cpu_model(info) == expected
    assert cpu_model(tmp_path / "missing") == expected


def test_cpu_model_of_this_machine_is_a_name():
    name = cpu_model()
    assert isinstance(name, str) and name.strip() == name and name


def test_matmul_gflops_fp32_is_a_plausible_rate_and_restores_threads():
    before = torch.get_num_threads()
    rate = matmul_gflops(torch.float32, threads=1, max_size=256)
    assert torch.get_num_threads() == before
    # one core of anything that runs the test suite does 0.1–10,000 GFLOP/s in fp32
    assert math.isfinite(rate) and 0.1 < rate < 1e4


def test_matmul_gflops_stays_short_for_a_slow_dtype():
    # bf16 is ~50x slower than fp32 on CPUs without bf16 hardware: the size search must stop early
    t0 = time.perf_counter()
    rate = matmul_gflops(torch.bfloat16, threads=1, min_seconds=0.01, max_size=4096)  # 137 GFLOP at 4096
    assert rate > 0
    assert time.perf_counter() - t0 < 20.0


def test_matmul_gflops_rejects_bad_arguments():
    with pytest.raises(ValueError, match="floating-point"):
        matmul_gflops(torch.int32)
    with pytest.raises(ValueError, match="threads"):
        matmul_gflops(torch.float32, threads=0)
