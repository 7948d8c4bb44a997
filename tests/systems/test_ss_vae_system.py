"""The ``ss_vae`` system: official losses, IoU metric, reconstruction image and official init_from files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trellis2.models.presets import preset_kwargs
from trellis2.registry import SYSTEMS
from trellis2.systems.ss_vae import SSVAESystem, occupancy_iou, occupancy_losses, occupancy_views

LOSS = {"type": "dice", "kl": 1e-3}


def _model():
    return {"encoder": {"name": "ss_vae_encoder", **preset_kwargs("ss_vae_encoder", "tiny")},
            "decoder": {"name": "ss_vae_decoder", **preset_kwargs("ss_vae_decoder", "tiny")}}


def _grids(n=2, g=16, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 1, g, g, g, generator=gen) > 0.8).float()


def test_losses_follow_the_official_formulas():
    y = _grids()
    logits = torch.randn(y.shape, generator=torch.Generator().manual_seed(1))
    p = torch.sigmoid(logits)
    dice = 1 - (2 * (p * y).sum() + 1) / (p.sum() + y.sum() + 1)  # one term over the whole batch
    assert torch.allclose(occupancy_losses(logits, y, "dice"), dice)
    assert torch.allclose(occupancy_losses(logits, y, "l1"), (p - y).abs().mean())
    assert torch.allclose(occupancy_losses(logits, y, "bce"), torch.nn.functional.binary_cross_entropy(p, y), atol=1e-6)
    assert torch.allclose(occupancy_losses(logits, y, "dice_bce"),
                          dice + torch.nn.functional.binary_cross_entropy(p, y), atol=1e-6)
    perfect = (y * 2 - 1) * 30
    assert occupancy_losses(perfect, y, "dice") < 1e-6 and occupancy_losses(-perfect, y, "dice") > 0.999
    with pytest.raises(ValueError, match="unknown loss type"):
        occupancy_losses(logits, y, "focal")


def test_iou_per_sample():
    a = torch.zeros(3, 1, 4, 4, 4, dtype=torch.bool)
    b = a.clone()
    a[0, 0, :2] = True
    b[0, 0, :1] = True          # 16 of 32: 0.5
    a[1, 0, 0, 0, 0] = True     # disjoint: 0
    b[1, 0, 3, 3, 3] = True     # sample 2 empty in both: 1
    assert occupancy_iou(a, b).tolist() == [0.5, 0.0, 1.0]


def test_total_loss_and_config_checks():
    system = SYSTEMS.get("ss_vae")(_model(), loss=LOSS)
    terms = system.compute_losses({"occupancy": _grids()}, train=False)
    assert torch.allclose(terms["loss"], terms["dice"] + 1e-3 * terms["kl"])
    assert set(terms) == {"dice", "kl", "loss"}
    with pytest.raises(ValueError, match="exactly the keys"):
        SSVAESystem(_model(), loss={"type": "dice"})
    with pytest.raises(ValueError, match="unknown"):
        SSVAESystem(_model(), loss={"type": "hinge", "kl": 0.0})
    with pytest.raises(ValueError, match="occupancy"):
        system.compute_losses({"shape": None}, train=True)


def test_training_samples_the_posterior_reproducibly():
    system = SSVAESystem(_model(), loss=LOSS, seed=3)
    x = {"occupancy": _grids()}
    a, b = system.compute_losses(x, train=True), system.compute_losses(x, train=True)
    mean = system.compute_losses(x, train=False)
    assert torch.equal(a["loss"], b["loss"]) and not torch.equal(a["loss"], mean["loss"])
    # a generator of the caller's own (a training loop outside a Trainer) gives fresh noise per call
    gen = torch.Generator().manual_seed(5)
    c, d = system.compute_losses(x, train=True, generator=gen), system.compute_losses(x, train=True, generator=gen)
    again = system.compute_losses(x, train=True, generator=torch.Generator().manual_seed(5))
    assert not torch.equal(c["loss"], d["loss"]) and torch.equal(c["loss"], again["loss"])
    assert torch.equal(system.compute_losses(x, train=False, generator=gen)["loss"], mean["loss"])


def test_training_on_the_posterior_mean_is_the_validation_loss():
    system = SSVAESystem(_model(), loss={"type": "dice_bce", "kl": 1e-3}, seed=3, sample_posterior=False)
    x = {"occupancy": _grids()}
    train = system.compute_losses(x, train=True, generator=torch.Generator().manual_seed(5))
    assert set(train) == {"dice_bce", "kl", "loss"}
    assert torch.equal(train["loss"], system.compute_losses(x, train=False)["loss"])


def test_views_and_reconstruction_image():
    occ = torch.zeros(8, 8, 8, dtype=torch.bool)
    occ[2, 5, 7] = True
    occ[6, 5, 7] = True         # hidden behind (2, 5, 7) along x
    views = occupancy_views(occ)
    assert views.shape == (8, 24)
    assert views[5, 7] == pytest.approx(1 - 0.75 * 2 / 7)            # along x: nearest at depth 2
    assert views[2, 8 + 7] == pytest.approx(1 - 0.75 * 5 / 7)        # along y: (x, z) = (2, 7) at depth 5
    assert views[6, 16 + 5] == pytest.approx(1 - 0.75 * 7 / 7)       # along z: (x, y) = (6, 5) at depth 7
    assert np.count_nonzero(views) == 1 + 2 + 2  # the two voxels overlap along x
    system = SSVAESystem(_model(), loss=LOSS)
    x = _grids(3)
    img = system.reconstruction_image(x, system.reconstruct(x), max_samples=2)
    assert img.shape == (2 * 16, 6 * 16, 3) and img.dtype == np.uint8
    assert np.array_equal(img[:16, :48, 0], (occupancy_views(x[0, 0] > 0.5) * 255).round().astype(np.uint8))


def test_init_from_official_per_network_files(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    source = SSVAESystem(_model(), loss=LOSS)
    files = {}
    for name in ("encoder", "decoder"):  # official files: the network's own keys, fp16
        files[name] = tmp_path / f"ss_{name[:3]}_conv3d_16l8_fp16.safetensors"
        save_file({k: v.half().contiguous() for k, v in getattr(source, name).state_dict().items()}, str(files[name]))
    # the two files share every key name: only the shapes tell them apart
    assert set(source.encoder.state_dict()) == set(source.decoder.state_dict())
    for init in ([str(files["decoder"]), str(files["encoder"])], {"encoder": str(files["encoder"]),
                                                                  "decoder": str(files["decoder"])}):
        target = SSVAESystem(_model(), loss=LOSS)
        report = target.load_initial_weights(init)
        assert not report.unexpected and not report.mismatched and not report.missing
        for name in ("encoder", "decoder"):
            for k, v in getattr(source, name).state_dict().items():
                assert torch.equal(getattr(target, name).state_dict()[k], v.half().float()), (name, k)
    save_file({"input_layer.weight": torch.zeros(1)}, str(tmp_path / "odd.safetensors"))
    with pytest.raises(ValueError, match="matches none"):
        SSVAESystem(_model(), loss=LOSS).load_initial_weights(str(tmp_path / "odd.safetensors"))
