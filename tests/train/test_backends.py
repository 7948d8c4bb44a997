"""`sparse.backend` chooses the sparse-convolution kernels of a whole run from the config."""

from __future__ import annotations

import json

import pytest
import torch

from trellis2.train.config import compose_config
from trellis2.train.run import run


class _CountingKernel:
    """Counts the launches ``kernel[grid](...)`` of a Triton kernel."""

    def __init__(self, kernel):
        self.kernel, self.calls = kernel, 0

    def __getitem__(self, grid):
        launch = self.kernel[grid]

        def counted(*args, **kwargs):
            self.calls += 1
            return launch(*args, **kwargs)

        return counted


@pytest.mark.slow
@pytest.mark.timeout(3000)  # Triton's interpreter runs every kernel in Python on a CPU
def test_sparse_backend_triton_runs_the_triton_kernels(tmp_path, monkeypatch, one_torch_thread):
    pytest.importorskip("triton")
    from trellis2.sparse.backends.torch_backend import TorchBackend
    from trellis2.sparse.backends.triton_backend import kernel_module

    interpret = not torch.cuda.is_available()
    kernels = kernel_module(interpret)
    fwd = _CountingKernel(kernels.masked_conv_fwd_kernel)
    wgrad = _CountingKernel(kernels.masked_conv_wgrad_kernel)
    monkeypatch.setattr(kernels, "masked_conv_fwd_kernel", fwd)
    monkeypatch.setattr(kernels, "masked_conv_wgrad_kernel", wgrad)
    torch_calls = []
    original = TorchBackend.submanifold_conv3d
    monkeypatch.setattr(TorchBackend, "submanifold_conv3d",
                        lambda self, *a, **k: torch_calls.append(1) or original(self, *a, **k))

    cfg = compose_config(["+experiment=scvae_stage1", "debug=fast", "sparse.backend=triton", "trainer/precision=fp32",
                          "trainer.max_steps=1", "trainer.limit_val_batches=0", "data.max_batch_size=1"],
                         output_dir=tmp_path)
    assert run(cfg) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["global_step"] == 1
    # the tiny SC-VAE has 20 submanifold convolutions: forward, input gradient (both the forward kernel) and
    # weight gradient of each ran in Triton, none in the torch backend
    assert fwd.calls >= 2 * 20 and wgrad.calls >= 20, (fwd.calls, wgrad.calls)
    assert not torch_calls
    saved = (tmp_path / "config.yaml").read_text()
    assert "backend: triton" in saved  # recorded in the run's config
