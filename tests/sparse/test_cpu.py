"""CPU model name and measured matmul rate."""

from __future__ import annotations

import math
import platform
import time

import pytest
import torch

from trellis2.sparse.cpu import cpu_model, matmul_gflops, onednn_available, onednn_mm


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
    with pytest.raises(ValueError, match="engine"):
        matmul_gflops(torch.float32, engine="blas")


needs_onednn = pytest.mark.skipif(not onednn_available(), reason="this PyTorch build has no oneDNN")


@needs_onednn
def test_onednn_mm_equals_torch_mm_for_every_operand_layout():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(16, 27, 24, generator=g)
    x = torch.randn(300, 24, generator=g)
    bias = torch.randn(16, generator=g)
    cases = {
        "row-major": (x, w[:, 5, :].t().contiguous()),
        "transposed b": (x, w[:, 5, :].contiguous().t()),
        "row-strided slice b (copied)": (x, w[:, 5, :].t()),  # strides (1, 27·24)
        "transposed a": (x.t().contiguous().t(), w[:, 0, :].t().contiguous()),
        "row-strided slice a": (torch.randn(300, 48, generator=g)[:, :24], w[:, 1, :].t()),
    }
    for name, (a, b) in cases.items():
        expect = (a.double() @ b.double()).float()
        torch.testing.assert_close(onednn_mm(a, b), expect, rtol=1e-5, atol=1e-4, msg=name)
        torch.testing.assert_close(onednn_mm(a, b, bias), expect + bias, rtol=1e-5, atol=1e-4, msg=name)
    # empty operands (oneDNN rejects them) follow torch.mm
    assert onednn_mm(torch.zeros(0, 24), w[:, 0, :].t()).shape == (0, 16)
    assert torch.equal(onednn_mm(torch.zeros(5, 0), torch.zeros(0, 16)), torch.zeros(5, 16))


@needs_onednn
def test_matmul_gflops_measures_the_onednn_engine():
    rate = matmul_gflops(torch.float32, engine="onednn", threads=1, max_size=256)
    assert math.isfinite(rate) and 0.1 < rate < 1e4
