"""Triton backend (Triton's interpreter on a CPU): forward/backward agree with the torch backend and conv3d.

The interpreter is slow (about a second per kernel call at N ≈ 500), so cases stay small.
"""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("triton")

from sparse_helpers import dense_conv_reference, random_coords  # noqa: E402
from trellis2.sparse import SparseTensor, SubMConv3d, build_neighbor_map  # noqa: E402
from trellis2.sparse.backends.torch_backend import TorchBackend, neighbor_masks  # noqa: E402
from trellis2.sparse.backends.triton_backend import TritonBackend, build_triton_plan  # noqa: E402


def device():
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def rand(shape, seed, dtype=torch.float32):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype).to(device())


def run_both(c, ci, co, backend, dilation=1, bias=True, dtype=torch.float32, seed=0):
    c = c.to(device())
    nmap = build_neighbor_map(c, 3, dilation)
    x0 = rand((c.shape[0], ci), seed, dtype)
    w0 = rand((co, 3, 3, 3, ci), seed + 1) * 0.2
    b0 = rand((co,), seed + 2) if bias else None
    g = rand((c.shape[0], co), seed + 3, dtype)
    results = []
    for be in (backend, TorchBackend()):
        x = x0.clone().requires_grad_()
        w = w0.clone().requires_grad_()
        b = None if b0 is None else b0.clone().requires_grad_()
        out = be.submanifold_conv3d(x, w.to(dtype), None if b is None else b.to(dtype), nmap)
        grads = torch.autograd.grad(out, [t for t in (x, w, b) if t is not None], g)
        results.append((out, *grads))
    return results, (x0, w0, b0, c)


@pytest.mark.parametrize(
    "ci,co,splitk,block_rows,dilation",
    [(24, 40, 1, None, 1), (16, 16, 2, 16, 2), (70, 8, 3, 32, 1)],
)
def test_forward_backward_match_torch_fp32(ci, co, splitk, block_rows, dilation):
    c = random_coords((150, 90), (7, 6, 8), seed=ci)
    (tri, ref), (x0, w0, b0, cc) = run_both(c, ci, co, TritonBackend(block_rows, splitk), dilation)
    for a, r in zip(tri, ref):
        assert float((a - r).norm() / r.norm()) < 1e-5
    dense = dense_conv_reference(x0.double(), cc, w0.double(), b0.double(), dilation)
    assert float((tri[0].double() - dense).norm() / dense.norm()) < 1e-5


@pytest.mark.parametrize("dtype,tol", [(torch.bfloat16, 1e-2), (torch.float16, 2e-3)])
def test_half_types(dtype, tol):
    c = random_coords((200,), (7, 7, 7), seed=5)
    (tri, ref), (x0, w0, b0, cc) = run_both(c, 32, 16, TritonBackend(), dtype=dtype, bias=False)
    assert tri[0].dtype == dtype and tri[1].dtype == dtype
    dense = dense_conv_reference(x0.double(), cc, w0.to(dtype).double(), None)
    assert float((tri[0].double() - dense).norm() / dense.norm()) < tol
    for a, r in zip(tri[1:], ref[1:]):
        assert float((a.double() - r.double()).norm() / r.double().norm()) < 2 * tol


def test_edge_sizes_and_module():
    for n in (0, 1):
        c = random_coords((n,), (3, 3, 3), seed=n, corners=False)
        (tri, ref), _ = run_both(c, 8, 4, TritonBackend(), bias=True)
        for a, r in zip(tri, ref):
            assert a.shape == r.shape
            torch.testing.assert_close(a, r, atol=1e-5, rtol=1e-5)
    c = random_coords((60, 40), (5, 5, 5), seed=9).to(device())
    x = SparseTensor(rand((100, 8), 10), c)
    m = SubMConv3d(8, 8, backend="triton").to(device())
    out = m(x)
    m.backend = "torch"
    torch.testing.assert_close(out.feats, m(x).feats, atol=1e-5, rtol=1e-5)


def test_plan_invariants():
    c = random_coords((300,), (8, 8, 8), seed=11)
    nmap = build_neighbor_map(c)
    plan = build_triton_plan(nmap, 32)
    n = c.shape[0]
    rows = plan.rows.long()
    assert torch.equal(torch.sort(rows).values, torch.arange(n))
    masks = neighbor_masks(nmap.table)
    assert plan.num_blocks == -(-n // 32)
    for b in range(plan.num_blocks):
        union = sum(1 << int(v) for v in plan.vk[plan.vk_seg[b] : plan.vk_seg[b + 1]])
        members = masks[rows[b * 32 : (b + 1) * 32]]
        assert bool(((members & ~union) == 0).all())
        assert union == _or(members)  # exactly the union, no extra offsets


def _or(t: torch.Tensor) -> int:
    u = 0
    for m in t.tolist():
        u |= m
    return u


def test_cpu_runs_the_interpreter_unless_compiled_kernels_are_forced(monkeypatch):
    import os

    if torch.cuda.is_available():
        pytest.skip("CPU-only behaviour")
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)  # the choice does not come from the environment
    c = random_coords((10,), (3, 3, 3), seed=12)
    x, w = torch.randn(10, 4), torch.randn(4, 3, 3, 3, 4)
    out = TritonBackend().submanifold_conv3d(x, w, None, build_neighbor_map(c))
    torch.testing.assert_close(out, TorchBackend().submanifold_conv3d(x, w, None, build_neighbor_map(c)))
    assert "TRITON_INTERPRET" not in os.environ
    with pytest.raises(RuntimeError, match="interpret=True"):
        TritonBackend(interpret=False).submanifold_conv3d(x, w, None, build_neighbor_map(c))
    with pytest.raises(TypeError, match="float64"):
        TritonBackend().submanifold_conv3d(
            torch.randn(10, 4, dtype=torch.float64), torch.randn(4, 3, 3, 3, 4, dtype=torch.float64), None, build_neighbor_map(c)
        )
