"""Submanifold convolution (torch backend): dense reference, gradients, invariances, dtypes, determinism."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from sparse_helpers import dense_conv_reference, random_coords, shell_coords
from trellis2.registry import SPARSE_CONV_BACKENDS, UnknownPluginError
from trellis2.sparse import (
    SparseTensor,
    SubMConv3d,
    build_neighbor_map,
    get_default_backend,
    set_default_backend,
    submanifold_conv3d,
    use_backend,
)
from trellis2.sparse.backends.torch_backend import Gemm, KernelMatrices, TorchBackend, build_masked_plan, neighbor_masks
from trellis2.sparse.cpu import onednn_available, onednn_supports

ALGORITHMS = ["masked", "offset"]


def conv(feats, coords, weight, bias, algorithm, dilation=1, **kw):
    nmap = build_neighbor_map(coords, weight.shape[1], dilation)
    return TorchBackend(algorithm, **kw).submanifold_conv3d(feats, weight, bias, nmap)


def rand(shape, seed, dtype=torch.float64):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("k,d", [(3, 1), (3, 2), (1, 1), (5, 1)])
def test_matches_dense_conv3d(algorithm, k, d, coords_b2):
    ci, co = 5, 6
    x = rand((coords_b2.shape[0], ci), 0)
    w = rand((co, k, k, k, ci), 1)
    b = rand((co,), 2)
    if algorithm == "masked" and k == 5:
        with pytest.raises(ValueError, match="63"):
            conv(x, coords_b2, w, b, algorithm, d)
        return
    out = conv(x, coords_b2, w, b, algorithm, d)
    ref = dense_conv_reference(x, coords_b2, w, b, d)
    torch.testing.assert_close(out, ref, atol=1e-10, rtol=0)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_fp32_relative_error(algorithm):
    c = shell_coords(20)
    x = rand((c.shape[0], 32), 3, torch.float32)
    w = rand((16, 3, 3, 3, 32), 4, torch.float32) * 0.1
    out = conv(x, c, w, None, algorithm)
    ref = dense_conv_reference(x.double(), c, w.double(), None)
    rel = (out.double() - ref).norm() / ref.norm()
    assert rel < 1e-5


@pytest.mark.parametrize("tol", [0.0, 0.1, 10.0])
def test_masked_padding_tolerance_changes_nothing(tol):
    c = shell_coords(14)
    x = rand((c.shape[0], 4), 5)
    w = rand((3, 3, 3, 3, 4), 6)
    ref = conv(x, c, w, None, "offset")
    torch.testing.assert_close(conv(x, c, w, None, "masked", pad_tolerance=tol), ref, atol=1e-10, rtol=0)


@pytest.mark.parametrize("chunk_bytes", [1, 4096, 1 << 24])
def test_masked_chunking_changes_nothing(chunk_bytes):
    c = random_coords((200,), (6, 6, 6), seed=7)
    x = rand((c.shape[0], 6), 8)
    w = rand((5, 3, 3, 3, 6), 9)
    ref = conv(x, c, w, None, "offset")
    torch.testing.assert_close(conv(x, c, w, None, "masked", chunk_bytes=chunk_bytes), ref, atol=1e-10, rtol=0)


@pytest.mark.parametrize("min_rows,max_rows,quantum", [(1, 512, 1), (32, 64, 8), (16, 16, 16)])
def test_masked_plan_invariants(min_rows, max_rows, quantum):
    c = shell_coords(16)
    nmap = build_neighbor_map(c)
    tol = 0.1
    plan = build_masked_plan(nmap, tol, min_block_rows=min_rows, max_chunk_rows=max_rows, row_quantum=quantum)
    n = c.shape[0]
    assert torch.equal(torch.sort(plan.order).values, torch.arange(n))  # a permutation
    assert torch.equal(plan.inverse[plan.order], torch.arange(n))
    masks = neighbor_masks(nmap.table)
    assert plan.num_pairs == int((nmap.table >= 0).sum())
    assert plan.num_pairs <= plan.padded_pairs <= plan.executed_pairs
    if min_rows == 1:  # without a minimum block size the padding bound is exact
        assert plan.padded_pairs <= (1 + tol) * plan.num_pairs
    else:
        assert all(e - s >= min_rows for s, e, _ in plan.blocks[:-1])
    covered = torch.zeros(n, dtype=torch.bool)
    for start, end, uid in plan.blocks:
        union = sum(1 << v for v in plan.unions[uid].tolist())
        members = masks[plan.order[start:end]]
        assert bool(((members & ~union) == 0).all())  # union covers its members' masks
    block_of = {}
    for b, (start, end, uid) in enumerate(plan.blocks):
        for r in range(start, end):
            block_of[r] = (b, end, uid)
    assert len(plan.chunk_valid) == len(plan.chunks)
    for (start, rows, uid, gstart), chunk_valid in zip(plan.chunks, plan.chunk_valid):
        assert rows <= max_rows and (rows % quantum == 0 or rows == max_rows)
        _, end, buid = block_of[start]
        assert buid == uid
        k = plan.union_sizes[uid]
        g = plan.gather[gstart : gstart + rows * k].view(rows, k)
        valid = min(rows, end - start)
        assert chunk_valid == valid  # the rows scattered to the output
        expect = nmap.table[plan.order[start : start + valid]][:, plan.unions[uid]].long()
        expect[expect < 0] = n
        assert torch.equal(g[:valid], expect)
        assert bool((g[valid:] == n).all())  # padding rows read the zero row
        covered[start : start + valid] = True
    assert bool(covered.all())
    assert plan.pad_rows < max(quantum, 1) + 1


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_gradcheck_fp64(algorithm):
    c = random_coords((40, 30), (4, 5, 4), seed=11)
    x = rand((c.shape[0], 3), 12).requires_grad_()
    w = rand((2, 3, 3, 3, 3), 13).requires_grad_()
    b = rand((2,), 14).requires_grad_()
    nmap = build_neighbor_map(c)
    be = TorchBackend(algorithm)
    assert torch.autograd.gradcheck(lambda x, w, b: be.submanifold_conv3d(x, w, b, nmap), (x, w, b))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_gradients_match_dense_autograd(algorithm, coords_b2):
    ci, co = 7, 5
    x0 = rand((coords_b2.shape[0], ci), 15)
    w0 = rand((co, 3, 3, 3, ci), 16)
    b0 = rand((co,), 17)
    g = rand((coords_b2.shape[0], co), 18)
    grads = []
    for fn in (lambda x, w, b: conv(x, coords_b2, w, b, algorithm), lambda x, w, b: dense_conv_reference(x, coords_b2, w, b)):
        x, w, b = (t.clone().requires_grad_() for t in (x0, w0, b0))
        (fn(x, w, b) * g).sum().backward()
        grads.append((x.grad, w.grad, b.grad))
    for a, r in zip(*grads):
        torch.testing.assert_close(a, r, atol=1e-10, rtol=0)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_batch_equals_per_sample(algorithm):
    ca = random_coords((80,), (5, 5, 5), seed=19)
    cb = random_coords((60,), (5, 5, 5), seed=20)
    cb[:, 0] = 1
    c = torch.cat([ca, cb])
    x = rand((c.shape[0], 4), 21)
    w = rand((3, 3, 3, 3, 4), 22)
    both = conv(x, c, w, None, algorithm)
    cb0 = cb.clone()
    cb0[:, 0] = 0
    sep = torch.cat([conv(x[:80], ca, w, None, algorithm), conv(x[80:], cb0, w, None, algorithm)])
    torch.testing.assert_close(both, sep, atol=1e-12, rtol=0)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_permutation_and_translation_equivariance(algorithm):
    c = random_coords((150,), (6, 6, 6), seed=23)
    x = rand((c.shape[0], 4), 24)
    w = rand((3, 3, 3, 3, 4), 25)
    out = conv(x, c, w, None, algorithm)
    perm = torch.randperm(c.shape[0], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(conv(x[perm], c[perm], w, None, algorithm), out[perm], atol=1e-12, rtol=0)
    shifted = c + torch.tensor([0, 17, 3, 250], dtype=torch.int32)
    torch.testing.assert_close(conv(x, shifted, w, None, algorithm), out, atol=1e-12, rtol=0)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_linearity_and_isolated_voxel(algorithm):
    c = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 5, 5, 5]], dtype=torch.int32)  # row 2 is isolated
    x1, x2 = rand((3, 4), 26), rand((3, 4), 27)
    w = rand((2, 3, 3, 3, 4), 28)
    b = rand((2,), 29)
    out = conv(x1, c, w, b, algorithm)
    torch.testing.assert_close(out[2], x1[2] @ w[:, 1, 1, 1, :].t() + b, atol=1e-12, rtol=0)
    lin = conv(2 * x1 + 3 * x2, c, w, None, algorithm)
    torch.testing.assert_close(lin, 2 * conv(x1, c, w, None, algorithm) + 3 * conv(x2, c, w, None, algorithm))
    # row 0 sees row 1 at offset dx=+1 (column 9·2 + 3 + 1 = 22)
    torch.testing.assert_close(out[0], x1[0] @ w[:, 1, 1, 1].t() + x1[1] @ w[:, 2, 1, 1].t() + b)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("ci,co", [(24, 40), (64, 16), (3, 1), (128, 1024)])
def test_edge_shapes(algorithm, ci, co):
    for n in (0, 1, 37):
        c = random_coords((n,), (4, 4, 4), seed=n, corners=False)
        x = rand((n, ci), 30)
        w = rand((co, 3, 3, 3, ci), 31)
        b = rand((co,), 32)
        if n == 0:
            xg = x.clone().requires_grad_()
            out = conv(xg, c, w, b, algorithm)
            assert out.shape == (0, co)
            out.sum().backward()
            assert xg.grad.shape == (0, ci)
            continue
        torch.testing.assert_close(conv(x, c, w, b, algorithm), dense_conv_reference(x, c, w, b), atol=1e-10, rtol=0)


def test_empty_batch_element():
    c = random_coords((30, 0, 20), (4, 4, 4), seed=33)
    x = SparseTensor(rand((c.shape[0], 3), 34), c, batch_size=3)
    m = SubMConv3d(3, 2).double()
    out = m(x)
    assert out.batch_size == 3 and out.structure is x.structure
    torch.testing.assert_close(out.feats, dense_conv_reference(x.feats, c, m.weight, m.bias, batch_size=3))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype,tol", [(torch.bfloat16, 1e-2), (torch.float16, 2e-3), (torch.float32, 1e-6)])
def test_low_precision(algorithm, dtype, tol):
    c = shell_coords(12)
    x = rand((c.shape[0], 32), 35, torch.float32)
    w = rand((24, 3, 3, 3, 32), 36, torch.float32) * 0.1
    b = rand((24,), 37, torch.float32)
    xq = x.to(dtype).requires_grad_()
    out = conv(xq, c, w.to(dtype), b.to(dtype), algorithm)
    assert out.dtype == dtype
    ref = dense_conv_reference(xq.detach().double(), c, w.to(dtype).double(), b.to(dtype).double())
    assert float((out.detach().double() - ref).norm() / ref.norm()) < tol
    out.float().sum().backward()
    assert xq.grad.dtype == dtype and torch.isfinite(xq.grad.float()).all()


def test_weight_cast_to_feature_dtype():
    c = random_coords((50,), (4, 4, 4), seed=38)
    m = SubMConv3d(4, 3)  # fp32 parameters
    x = SparseTensor(rand((50, 4), 39, torch.bfloat16), c)
    out = m(x)
    assert out.dtype == torch.bfloat16
    out.feats.float().sum().backward()
    assert m.weight.grad.dtype == torch.float32


def test_algorithms_agree_bitwise_across_runs_and_closely_with_each_other():
    c = shell_coords(18)
    x = rand((c.shape[0], 16), 40, torch.float32)
    w = rand((16, 3, 3, 3, 16), 41, torch.float32)
    a = conv(x, c, w, None, "masked")
    assert torch.equal(a, conv(x, c, w, None, "masked"))
    o = conv(x, c, w, None, "offset")
    torch.testing.assert_close(a, o, rtol=1e-5, atol=1e-4)


def test_gemm_engine_rule_and_errors():
    cpu, meta = torch.device("cpu"), torch.device("meta")
    fp32_engine = "onednn" if onednn_available() else "mm"
    assert Gemm("auto", torch.float32, cpu).engine == fp32_engine
    for dtype in (torch.float64, torch.bfloat16, torch.float16):  # half types reach oneDNN through torch.mm
        assert Gemm("auto", dtype, cpu).engine == "mm"
    assert Gemm("auto", torch.float32, meta).engine == "mm"  # other devices: torch.mm (cuBLAS on GPUs)
    assert Gemm("mm", torch.float32, cpu).engine == "mm"
    with pytest.raises(ValueError, match="CPU tensors"):
        Gemm("onednn", torch.float32, meta)
    with pytest.raises(ValueError, match="GEMM engine"):
        TorchBackend(gemm="blas")


@pytest.mark.skipif(not onednn_available(), reason="this PyTorch build has no oneDNN")
def test_onednn_engine_refuses_a_dtype_this_cpu_cannot_run():
    """An AVX2-only CPU has no oneDNN bf16 matmul: asking for it is a clear error, not a primitive failure
    deep in the convolution; ``auto`` never picks oneDNN for half types."""
    cpu = torch.device("cpu")
    assert Gemm("auto", torch.bfloat16, cpu).engine == "mm"
    if onednn_supports(torch.bfloat16):
        assert Gemm("onednn", torch.bfloat16, cpu).engine == "onednn"
    else:
        with pytest.raises(ValueError, match="no torch.bfloat16 matmul on this CPU"):
            Gemm("onednn", torch.bfloat16, cpu)


@pytest.mark.skipif(not onednn_available(), reason="this PyTorch build has no oneDNN")
@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_gemm_engines_agree_forward_and_backward(algorithm, dtype):
    """oneDNN (the fp32 CPU default) and torch.mm give the same convolution and gradients, with bias,
    for a single-union block (strided weight views) and for many unions (stacked weights)."""
    if not onednn_supports(dtype):
        pytest.skip(f"oneDNN has no {dtype} matmul on this CPU")
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=2e-2, atol=2e-2)
    for c in (random_coords((20,), (4, 4, 4), seed=3), shell_coords(16)):  # < 32 rows: one block
        nmap = build_neighbor_map(c)
        x0 = rand((c.shape[0], 12), 50, torch.float32).to(dtype)
        w0 = rand((10, 3, 3, 3, 12), 51, torch.float32) * 0.1
        b0 = rand((10,), 52, torch.float32)
        grads = []
        for engine in ("onednn", "mm"):
            x, w, b = (t.clone().requires_grad_() for t in (x0, w0, b0))
            out = TorchBackend(algorithm, gemm=engine).submanifold_conv3d(x, w, b, nmap)
            (out.float() * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
            grads.append((out.detach().float(), x.grad.float(), w.grad, b.grad))
        for got, expect in zip(*grads):
            torch.testing.assert_close(got, expect, **tol)


DETERMINISM_SCRIPT = r"""
import sys, torch
sys.path.insert(0, sys.argv[1]); sys.path.insert(0, sys.argv[2])
torch.set_num_threads(2)
from sparse_helpers import shell_coords
from trellis2.sparse import build_neighbor_map
from trellis2.sparse.backends.torch_backend import TorchBackend
c = shell_coords(48)
g = torch.Generator().manual_seed(0)
x = torch.randn(c.shape[0], 64, generator=g).requires_grad_()
w = (torch.randn(64, 3, 3, 3, 64, generator=g) * 0.05).requires_grad_()
digests = []
cases = [("masked", "auto"), ("offset", "auto"), ("masked", "mm")]
for alg, gemm in cases:
    for _ in range(3):
        x.grad = None; w.grad = None
        nmap = build_neighbor_map(c)
        out = TorchBackend(alg, gemm=gemm).submanifold_conv3d(x, w, None, nmap)
        (out * out).sum().backward()
        digests.append(((alg, gemm), hash(out.detach().numpy().tobytes()),
                        hash(x.grad.numpy().tobytes()), hash(w.grad.numpy().tobytes())))
print(*(len(set(d for d in digests if d[0] == case)) for case in cases))
"""


def test_bitwise_deterministic_at_two_threads(repo_root):
    """Repeated forward/backward at 2 intra-op threads is bit-identical (spconv's CPU path is not)."""
    here = os.path.dirname(__file__)
    env = dict(os.environ, OMP_NUM_THREADS="2", PYTHONHASHSEED="0")
    res = subprocess.run(
        [sys.executable, "-c", DETERMINISM_SCRIPT, str(repo_root), here], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["1", "1", "1"]  # each (algorithm, GEMM engine): one result


def test_module_parameters_and_state_dict():
    m = SubMConv3d(6, 10)
    sd = m.state_dict()
    assert set(sd) == {"weight", "bias"}
    assert sd["weight"].shape == (10, 3, 3, 3, 6) and sd["bias"].shape == (10,)
    assert SubMConv3d(6, 10, bias=False).bias is None
    # official-style checkpoint (Co, K, K, K, Ci) loads directly and matches the dense reference
    c = random_coords((60,), (5, 5, 5), seed=42)
    w = rand((10, 3, 3, 3, 6), 43, torch.float32)
    b = rand((10,), 44, torch.float32)
    m.load_state_dict({"weight": w, "bias": b})
    x = rand((60, 6), 45, torch.float32)
    out = m(SparseTensor(x, c)).feats
    torch.testing.assert_close(out.double(), dense_conv_reference(x.double(), c, w.double(), b.double()), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="odd"):
        SubMConv3d(2, 2, kernel_size=4)
    with pytest.raises(ValueError, match="expects"):
        m(SparseTensor(torch.zeros(60, 5), c))


def test_backend_selection(monkeypatch):
    calls = []

    @SPARSE_CONV_BACKENDS.register("recording-test", override=True)
    class Recording(TorchBackend):
        def submanifold_conv3d(self, *args):
            calls.append("rec")
            return super().submanifold_conv3d(*args)

    c = random_coords((20,), (3, 3, 3), seed=46)
    x = SparseTensor(torch.randn(20, 2), c)
    assert get_default_backend() == "torch"
    monkeypatch.setenv("TRELLIS2_SPARSE_BACKEND", "recording-test")
    SubMConv3d(2, 2)(x)
    assert calls == ["rec"]
    SubMConv3d(2, 2, backend="torch")(x)  # explicit module choice wins
    assert calls == ["rec"]
    monkeypatch.delenv("TRELLIS2_SPARSE_BACKEND")
    with use_backend("recording-test"):
        SubMConv3d(2, 2)(x)
    assert calls == ["rec", "rec"]
    SubMConv3d(2, 2)(x)
    assert calls == ["rec", "rec"]
    set_default_backend("recording-test")
    try:
        submanifold_conv3d(x, torch.randn(2, 3, 3, 3, 2))
        assert calls == ["rec"] * 3
    finally:
        set_default_backend(None)
    with pytest.raises(UnknownPluginError, match="torch"):
        SubMConv3d(2, 2, backend="nope")(x)


def test_bad_inputs_raise_clear_errors():
    c = random_coords((20,), (3, 3, 3), seed=47)
    nmap = build_neighbor_map(c)
    be = TorchBackend()
    with pytest.raises(ValueError, match="weight"):
        be.submanifold_conv3d(torch.randn(20, 4), torch.randn(2, 3, 3, 3, 5), None, nmap)
    with pytest.raises(ValueError, match="rows"):
        be.submanifold_conv3d(torch.randn(19, 4), torch.randn(2, 3, 3, 3, 4), None, nmap)
    with pytest.raises(ValueError, match="bias"):
        be.submanifold_conv3d(torch.randn(20, 4), torch.randn(2, 3, 3, 3, 4), torch.randn(3), nmap)
    with pytest.raises(ValueError, match="algorithm"):
        TorchBackend("fast")


def test_builtin_backends_registered():
    from trellis2.sparse.backends import TritonBackend

    assert {"torch", "triton"} <= set(SPARSE_CONV_BACKENDS.names())
    assert SPARSE_CONV_BACKENDS.get("torch") is TorchBackend
    assert SPARSE_CONV_BACKENDS.get("triton") is TritonBackend


@pytest.mark.parametrize("grad_in", [False, True])
def test_stacked_kernel_matrices_give_the_same_unions(grad_in):
    w = rand((5, 3, 3, 3, 4), 30)
    strided = KernelMatrices(w, grad_in=grad_in)
    stacked = KernelMatrices(w, grad_in=grad_in)
    stacked.stack()
    for v in range(27):
        assert torch.equal(stacked.stacked[v], strided.offset(v))
    buf = stacked.union_buffer(27)
    for offsets in ([0, 4, 5, 13, 26], [13], list(range(27))):
        u = torch.tensor(offsets)
        expect = torch.cat([strided.offset(v) for v in offsets])  # (k·IN, OUT)
        assert torch.equal(strided.union(u, None), expect)
        assert torch.equal(stacked.union(u, None, buf), expect)
    rng = torch.arange(9, 18)
    assert torch.equal(stacked.union(rng, (9, 18), buf), torch.cat([strided.offset(v) for v in range(9, 18)]))
