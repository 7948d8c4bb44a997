"""Attention backends: dense and packed variable-length attention against per-sample reference attention."""

from __future__ import annotations

import math

import pytest
import torch

from trellis2.models.attention import Segments, attention_backend_names, get_attention_backend
from trellis2.registry import UnknownPluginError

BACKENDS = [n for n in attention_backend_names() if n != "flash_attn" or torch.cuda.is_available()]

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # fast on a busy machine


def _naive(q, k, v):
    """[L, H, D] float64 softmax(q k^T / sqrt(d)) v."""
    logits = torch.einsum("lhd,shd->hls", q.double(), k.double()) / math.sqrt(q.shape[-1])
    return torch.einsum("hls,shd->lhd", logits.softmax(-1), v.double())


def _dtype(name):
    return torch.bfloat16 if name == "flash_attn" else torch.float32


def _dev(name):
    return "cuda" if name == "flash_attn" else "cpu"


def test_registry_names_and_error():
    assert {"sdpa", "reference"} <= set(attention_backend_names())
    with pytest.raises(UnknownPluginError, match="sdpa"):
        get_attention_backend("no_such_backend")


@pytest.mark.parametrize("name", BACKENDS)
def test_dense_matches_naive(name):
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, n, 4, 16, generator=g) for n in (17, 29, 29))
    out = get_attention_backend(name).dense(*(t.to(_dev(name), _dtype(name)) for t in (q, k, v))).double().cpu()
    ref = torch.stack([_naive(q[b], k[b], v[b]) for b in range(3)])
    tol = 2e-2 if name == "flash_attn" else 1e-6
    assert (out - ref).abs().max().item() <= tol


@pytest.mark.parametrize("name", BACKENDS)
def test_varlen_equals_per_sample_dense(name):
    g = torch.Generator().manual_seed(1)
    backend = get_attention_backend(name)
    tol = 2e-2 if name == "flash_attn" else 1e-6
    worst = 0.0
    for trial in range(8):
        B = int(torch.randint(1, 9, (1,), generator=g))
        lq = torch.randint(1, 301, (B,), generator=g).tolist()
        lk = lq if trial % 2 == 0 else torch.randint(1, 301, (B,), generator=g).tolist()
        if trial == 3:
            lq = lk = [57] * B  # uniform lengths: the unmasked fast path
        H, D = 2, 8
        q = torch.randn(sum(lq), H, D, generator=g)
        k, v = torch.randn(2, sum(lk), H, D, generator=g)
        qs, ks = Segments.from_lengths(lq), Segments.from_lengths(lk)
        out = backend.varlen(*(t.to(_dev(name), _dtype(name)) for t in (q, k, v)), qs, ks).double().cpu()
        qo, ko = qs.offsets(), ks.offsets()
        ref = torch.cat([_naive(q[qo[b]:qo[b + 1]], k[ko[b]:ko[b + 1]], v[ko[b]:ko[b + 1]]) for b in range(B)])
        worst = max(worst, (out - ref).abs().max().item())
    print(f"{name}: varlen vs per-sample dense max |diff| = {worst:.3g}")
    assert worst <= tol


@pytest.mark.parametrize("name", BACKENDS)
def test_cross_packed_queries_dense_keys(name):
    g = torch.Generator().manual_seed(2)
    lq = [5, 1, 40, 13]
    q = torch.randn(sum(lq), 3, 8, generator=g)
    k, v = torch.randn(2, 4, 11, 3, 8, generator=g)
    q_, k_, v_ = (t.to(_dev(name), _dtype(name)) for t in (q, k, v))
    out = get_attention_backend(name).cross(q_, Segments.from_lengths(lq), k_, v_)
    off = Segments.from_lengths(lq).offsets()
    ref = torch.cat([_naive(q[off[b]:off[b + 1]], k[b], v[b]) for b in range(4)])
    assert (out.double().cpu() - ref).abs().max().item() <= (2e-2 if name == "flash_attn" else 1e-6)


def test_sdpa_varlen_gradients_match_reference():
    g = torch.Generator().manual_seed(3)
    seg = Segments.from_lengths([3, 0, 20, 7])
    leaves = [torch.randn(seg.total, 2, 8, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    grads = []
    for name in ("sdpa", "reference"):
        out = get_attention_backend(name).varlen(*leaves, seg, seg)
        grads.append(torch.autograd.grad((out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum(),
                                         leaves))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-6)  # the reference computes in fp32


def test_varlen_rejects_mismatched_rows():
    backend = get_attention_backend("sdpa")
    seg = Segments.from_lengths([2, 3])
    with pytest.raises(ValueError, match="segments hold 5"):
        backend.varlen(torch.zeros(4, 1, 2), torch.zeros(5, 1, 2), torch.zeros(5, 1, 2), seg, seg)
