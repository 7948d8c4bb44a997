"""Flow DiT properties: zero output at init, init scales, sparse equivariance/isolation/shift invariance,
sparse-on-a-full-grid equals the dense model, input validation."""

from __future__ import annotations

import pytest
import torch

from trellis2.models import build
from trellis2.models.dit import rope_phases, timestep_sinusoid
from trellis2.registry import UnknownPluginError
from trellis2.sparse import SparseTensor

COND = 16  # small image-token width for CPU tests

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # fast on a busy machine


def _randomize(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Non-degenerate weights (the official init zeroes the head and the global modulation)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() >= 2:
                p.copy_(torch.randn(p.shape, generator=g) / p.shape[1] ** 0.5)
            elif name.endswith("gamma") or name.endswith("norm2.weight"):
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
    return model.eval()


def _sparse_batch(lengths, channels, seed=0, grid=12):
    g = torch.Generator().manual_seed(seed)
    coords, feats = [], []
    for b, n in enumerate(lengths):
        idx = torch.randperm(grid ** 3, generator=g)[:n].sort().values
        xyz = torch.stack([idx // grid ** 2, idx // grid % grid, idx % grid], dim=1)
        coords.append(torch.cat([torch.full((n, 1), b), xyz], dim=1))
        feats.append(torch.randn(n, channels, generator=g))
    return SparseTensor(torch.cat(feats), torch.cat(coords).int())


@pytest.fixture(scope="module")
def shape_model():
    return _randomize(build("shape_flow", preset="tiny", cond_channels=COND))


def _cond(B, seed=5, n=7):
    return torch.randn(B, n, COND, generator=torch.Generator().manual_seed(seed))


T2 = torch.tensor([300.0, 850.0])


def test_fresh_models_output_zero():
    x = _sparse_batch([5, 9], 32)
    m = build("shape_flow", preset="tiny", cond_channels=COND)
    assert torch.equal(m(x, T2, _cond(2)).feats, torch.zeros(14, 32))
    d = build("ss_flow", preset="tiny", cond_channels=COND, resolution=8)
    out = d(torch.randn(2, 8, 8, 8, 8), T2, _cond(2))
    assert out.shape == (2, 8, 8, 8, 8) and torch.equal(out, torch.zeros_like(out))


def test_dtype_cast_keeps_complex_rope_phases():
    d = build("ss_flow", preset="tiny", cond_channels=COND, resolution=4)
    ref = d.rope_phases.clone()
    d.to(torch.bfloat16)
    assert d.input_layer.weight.dtype == torch.bfloat16
    assert d.rope_phases.dtype == torch.complex64 and torch.equal(d.rope_phases, ref)


def test_scaled_init_stds():
    m = build("shape_flow", preset="small", cond_channels=64)
    C, L = m.model_channels, m.num_blocks
    blk = m.blocks[0]
    assert blk.self_attn.to_qkv.weight.std().item() == pytest.approx((2 / (5 * C)) ** 0.5, rel=0.02)
    assert blk.mlp.mlp[2].weight.std().item() == pytest.approx(1 / (5 * L * C) ** 0.5, rel=0.02)
    assert m.input_layer.weight.std().item() == pytest.approx(1 / 32 ** 0.5, rel=0.05)
    assert blk.modulation.std().item() == pytest.approx(1 / C ** 0.5, rel=0.05)
    assert torch.count_nonzero(m.adaLN_modulation[1].weight) == 0
    assert blk.mlp.mlp[0].weight.shape[0] == int(C * 5.3334)


def test_timestep_sinusoid_is_cos_then_sin():
    e = timestep_sinusoid(torch.tensor([0.0, 2.0]), 8)
    assert torch.equal(e[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    f = torch.exp(-torch.log(torch.tensor(1e4)) * torch.arange(4) / 4)
    assert torch.allclose(e[1], torch.cat([torch.cos(2 * f), torch.sin(2 * f)]))


def test_rope_phases_layout():
    p = rope_phases(torch.tensor([[1, 2, 3]]), 128)
    assert p.shape == (1, 64) and p.dtype == torch.complex64
    assert p[0, 63] == 1 + 0j
    f = 1.0 / 1e4 ** (torch.arange(21) / 21)
    assert torch.allclose(torch.angle(p[0, 21:42]), torch.remainder(2 * f + torch.pi, 2 * torch.pi) - torch.pi,
                          atol=1e-5)


@torch.no_grad()
def test_permuting_tokens_permutes_outputs(shape_model):
    x = _sparse_batch([23, 41], 32, seed=1)
    out = shape_model(x, T2, _cond(2)).feats
    perm = torch.cat([torch.randperm(23, generator=torch.Generator().manual_seed(2)),
                      23 + torch.randperm(41, generator=torch.Generator().manual_seed(3))])
    xp = SparseTensor(x.feats[perm], x.coords[perm])
    outp = shape_model(xp, T2, _cond(2)).feats
    assert (outp - out[perm]).abs().max().item() <= 1e-5


@torch.no_grad()
def test_samples_are_isolated(shape_model):
    x = _sparse_batch([23, 41, 7], 32, seed=4)
    t3, c3 = torch.tensor([100.0, 500.0, 900.0]), _cond(3)
    out = shape_model(x, t3, c3).feats
    for b, sl in enumerate(x.layout):
        xb = SparseTensor(x.feats[sl], torch.cat([torch.zeros_like(x.coords[sl, :1]), x.coords[sl, 1:]], dim=1))
        ob = shape_model(xb, t3[b:b + 1], c3[b:b + 1]).feats
        assert (ob - out[sl]).abs().max().item() <= 1e-5


@torch.no_grad()
def test_global_coordinate_shift_leaves_outputs_unchanged(shape_model):
    x = _sparse_batch([30, 19], 32, seed=6)
    out = shape_model(x, T2, _cond(2)).feats
    shift = torch.zeros_like(x.coords)
    shift[x.layout[1]] = torch.tensor([0, 5, 17, 300], dtype=torch.int32)  # sample 1 only
    moved = shape_model(SparseTensor(x.feats, x.coords + shift), T2, _cond(2)).feats
    diff = (moved - out).abs().max().item()
    print(f"sample 1 shifted by (5,17,300): max |diff| = {diff:.3g}")
    assert diff <= 1e-4
    # a non-uniform change of the coordinates does change the output (RoPE is active)
    warped = shape_model(SparseTensor(x.feats, x.coords * torch.tensor([1, 2, 1, 1], dtype=torch.int32)), T2,
                         _cond(2)).feats
    assert (warped - out).abs().max().item() > 1e-3


@torch.no_grad()
def test_sparse_model_on_full_grid_equals_dense_model():
    R = 8  # a full R^3 grid (the official check used 16^3; the property does not depend on R)
    dense = _randomize(build("ss_flow", preset="tiny", cond_channels=COND, resolution=R), seed=7)
    sparse = build("shape_flow", preset="tiny", cond_channels=COND, in_channels=8, out_channels=8)
    state = {k: v for k, v in dense.state_dict().items() if k != "rope_phases"}
    sparse.load_state_dict(state, strict=True)
    sparse.eval()
    x = torch.randn(2, 8, R, R, R, generator=torch.Generator().manual_seed(8))
    ref = dense(x, T2, _cond(2))
    r = torch.arange(R)
    xyz = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    coords = torch.cat([torch.cat([torch.full((R ** 3, 1), b), xyz], 1) for b in range(2)]).int()
    feats = x.reshape(2, 8, -1).transpose(1, 2).reshape(-1, 8)
    # shuffle the sparse rows within each sample: the sparse path must not rely on the dense order
    perm = torch.cat([torch.randperm(R ** 3, generator=torch.Generator().manual_seed(b)) + b * R ** 3 for b in range(2)])
    inv = torch.argsort(perm)
    out = sparse(SparseTensor(feats[perm], coords[perm]), T2, _cond(2)).feats[inv]
    out = out.reshape(2, R ** 3, 8).transpose(1, 2)
    diff = (out.reshape(ref.shape) - ref).abs().max().item()
    print(f"sparse on the full {R}^3 grid vs dense: max |diff| = {diff:.3g}")
    assert diff <= 1e-5


def test_bad_inputs_raise_clear_errors(shape_model):
    x = _sparse_batch([4, 5], 32)
    with pytest.raises(ValueError, match="cond must be"):
        shape_model(x, T2, torch.zeros(2, 3, COND + 1))
    with pytest.raises(ValueError, match=r"t must be \[B=2\]"):
        shape_model(x, torch.zeros(3), _cond(2))
    mat = build("material_flow", preset="tiny", cond_channels=COND)
    with pytest.raises(ValueError, match="needs concat_cond"):
        mat(x, T2, _cond(2))
    y = mat(x, T2, _cond(2), concat_cond=x.replace(torch.randn(9, 32)))
    assert y.feats.shape == (9, 32) and torch.equal(y.coords, x.coords)
    with pytest.raises(UnknownPluginError, match="reference"):
        build("ss_flow", preset="tiny", attn_backend="nope")
    with pytest.raises(ValueError, match="x must be"):
        build("ss_flow", preset="tiny")(torch.zeros(1, 8, 8, 8, 8), torch.zeros(1), torch.zeros(1, 2, 1024))
