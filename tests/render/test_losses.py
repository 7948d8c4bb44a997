from __future__ import annotations

import socket

import numpy as np
import pytest
import torch
from scipy import ndimage

from trellis2.render import LPIPSWeightsMissing, load_lpips, lpips_loss, ssim
from trellis2.render.losses import VGG16_FILENAME, _map_vgg_state, gaussian_window, lpips_weight_paths


def _ssim_reference(x: np.ndarray, y: np.ndarray) -> float:
    """Direct SSIM: Gaussian-weighted local statistics with zero padding (scipy), per channel."""
    g = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    win = np.outer(g, g) / np.outer(g, g).sum()
    vals = []
    for b in range(x.shape[0]):
        for c in range(x.shape[1]):
            a, d = x[b, c].astype(np.float64), y[b, c].astype(np.float64)
            f = lambda t: ndimage.correlate(t, win, mode="constant", cval=0.0)  # noqa: E731
            mu_a, mu_d = f(a), f(d)
            saa, sdd, sad = f(a * a) - mu_a**2, f(d * d) - mu_d**2, f(a * d) - mu_a * mu_d
            c1, c2 = 0.01**2, 0.03**2
            vals.append(((2 * mu_a * mu_d + c1) * (2 * sad + c2)) / ((mu_a**2 + mu_d**2 + c1) * (saa + sdd + c2)))
    return float(np.mean(vals))


def test_gaussian_window():
    w = gaussian_window()
    assert w.shape == (11, 11)
    assert torch.isclose(w.sum(), torch.tensor(1.0))
    g = torch.exp(-((torch.arange(11.0) - 5) ** 2) / (2 * 1.5**2))
    assert torch.allclose(w, torch.outer(g, g) / torch.outer(g, g).sum(), atol=1e-7)


def test_ssim_matches_direct_formula_and_properties():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 2, 24, 20, generator=g, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(x.shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    assert abs(float(ssim(x, y)) - _ssim_reference(x.numpy(), y.numpy())) < 1e-10
    assert abs(float(ssim(x, x)) - 1.0) < 1e-12
    assert abs(float(ssim(x, y)) - float(ssim(y, x))) < 1e-12
    z = (x + 0.4 * torch.randn(x.shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    assert float(ssim(x, z)) < float(ssim(x, y)) < 1.0
    assert ssim(x, y, reduction="none").shape == x.shape
    with pytest.raises(ValueError):
        ssim(x, y[:, :1])


def test_ssim_gradient_matches_finite_differences():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 2, 16, 16, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 2, 16, 16, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad(ssim(x, y), x)
    with torch.no_grad():
        for _ in range(4):
            d = torch.randn(x.shape, generator=g, dtype=torch.float64)
            fd = (ssim(x + 1e-6 * d, y) - ssim(x - 1e-6 * d, y)) / 2e-6
            assert torch.allclose((grad * d).sum(), fd, rtol=1e-5, atol=1e-9)


def _refuse(*args, **kwargs):
    raise AssertionError("network access attempted")


def _block_network(mp: pytest.MonkeyPatch) -> None:
    mp.setattr(socket.socket, "connect", _refuse)
    mp.setattr(socket, "create_connection", _refuse)
    mp.setattr(torch.hub, "load_state_dict_from_url", _refuse)
    mp.setattr(torch.hub, "download_url_to_file", _refuse)


@pytest.fixture
def no_network(monkeypatch):
    _block_network(monkeypatch)


@pytest.fixture(scope="module")
def random_lpips():
    with pytest.MonkeyPatch.context() as mp:  # building it must not touch the network
        _block_network(mp)
        return load_lpips(pretrained=False)


def test_lpips_random_backbone_is_frozen_eval_module(random_lpips):
    assert not random_lpips.training
    assert all(not p.requires_grad for p in random_lpips.parameters())


def test_lpips_loss_properties(random_lpips):
    g = torch.Generator().manual_seed(2)
    x = torch.rand(2, 3, 32, 32, generator=g)
    y = torch.rand(2, 3, 32, 32, generator=g)
    assert float(lpips_loss(random_lpips, x, x)) == pytest.approx(0.0, abs=1e-6)
    xg = x.clone().requires_grad_(True)
    d = lpips_loss(random_lpips, xg, y)
    assert float(d) > 0 and d.ndim == 0
    d.backward()
    assert torch.isfinite(xg.grad).all() and xg.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        lpips_loss(random_lpips, x[:, :1], y[:, :1])


def test_lpips_missing_weights_message(no_network, monkeypatch, tmp_path):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.delenv("TRELLIS2_LPIPS_VGG", raising=False)
    with pytest.raises(LPIPSWeightsMissing) as err:
        load_lpips()
    msg = str(err.value)
    assert VGG16_FILENAME in msg and str(tmp_path / "hub" / "checkpoints") in msg and "pretrained=False" in msg


def test_lpips_loads_torchvision_state_dict_from_local_path(no_network, random_lpips, tmp_path, monkeypatch):
    # a torchvision-style vgg16 state dict (features.N.*), random values, only the trunk tensors
    g = torch.Generator().manual_seed(3)
    state = {}
    for name, p in random_lpips.net.named_parameters():
        _, idx, kind = name.split(".")
        state[f"features.{idx}.{kind}"] = torch.randn(p.shape, generator=g)
    path = tmp_path / VGG16_FILENAME
    torch.save(state, path)
    model = load_lpips(backbone_path=tmp_path)  # a directory holding the file
    sd = model.state_dict()
    assert torch.equal(sd["net.slice1.0.weight"], state["features.0.weight"])
    assert torch.equal(sd["net.slice5.28.bias"], state["features.28.bias"])
    assert torch.equal(sd["net.slice3.14.weight"], state["features.14.weight"])
    # the environment variable is searched before torch hub's cache
    monkeypatch.setenv("TRELLIS2_LPIPS_VGG", str(path))
    assert lpips_weight_paths(None)[0] == path
    with pytest.raises(ValueError, match="lacks"):
        _map_vgg_state({"features.0.weight": state["features.0.weight"]}, random_lpips)
