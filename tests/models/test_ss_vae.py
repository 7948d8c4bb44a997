"""The sparse-structure VAE: parameter counts, official names/shapes and forward oracles, and the
properties of its pieces (pixel shuffle order, identity-initialised ResBlocks, posterior sampling)."""

from __future__ import annotations

import json

import pytest
import torch

from trellis2.models import build, load_model
from trellis2.models.presets import preset_names
from trellis2.models.ss_vae import ResBlock3d, SSVAEDecoder, SSVAEEncoder, pixel_shuffle_3d

OFFICIAL_KEYS = {
    "ss_vae_encoder": "trellis_v1_ss_vae_conv3d_16l8_fp16:encoder:SparseStructureEncoder",
    "ss_vae_decoder": "trellis_v1_ss_vae_conv3d_16l8_fp16:decoder:SparseStructureDecoder",
}
# the TRELLIS v1 checkpoint configs ss_{enc,dec}_conv3d_16l8_fp16.json
OFFICIAL_ARGS = {
    "SparseStructureEncoder": {"in_channels": 1, "latent_channels": 8, "num_res_blocks": 2,
                               "num_res_blocks_middle": 2, "channels": [32, 128, 512], "use_fp16": True},
    "SparseStructureDecoder": {"out_channels": 1, "latent_channels": 8, "num_res_blocks": 2,
                               "num_res_blocks_middle": 2, "channels": [512, 128, 32], "use_fp16": True},
}


def _count(m) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("name, expected", [("ss_vae_encoder", 59_298_192), ("ss_vae_decoder", 73_671_201)])
def test_paper_parameter_counts(name, expected):
    with torch.device("meta"):
        model = build(name, "paper")
    print(f"{name} paper: {_count(model):,} parameters")
    assert _count(model) == expected


@pytest.mark.parametrize("name", ["ss_vae_encoder", "ss_vae_decoder"])
def test_presets_exist_and_keep_the_paper_topology(name):
    assert set(preset_names(name)) >= {"paper", "small", "tiny"}
    with torch.device("meta"):
        paper, tiny = build(name, "paper"), build(name, "tiny")
    assert _count(tiny) < 1e6 < _count(paper)
    assert len(tiny.channels) == len(paper.channels) and tiny.latent_channels == paper.latent_channels


@pytest.fixture(scope="module")
def official(design_dir):
    return json.loads((design_dir / "official-state-dicts.json").read_text())


@pytest.mark.parametrize("cls_name, ours", [("SparseStructureEncoder", "ss_vae_encoder"),
                                            ("SparseStructureDecoder", "ss_vae_decoder")])
def test_official_builder_has_the_official_state_dict(official, cls_name, ours):
    entry = official[OFFICIAL_KEYS[ours]]
    with torch.device("meta"):
        model = load_model({"name": cls_name, "args": OFFICIAL_ARGS[cls_name]})
        preset = build(ours, "paper")
    mine = {k: list(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: list(v) for k, v in entry["state_dict"].items()}
    assert list(mine) == list(theirs)  # names and order
    assert mine == theirs
    assert _count(model) == entry["num_params"]
    assert {k: list(v.shape) for k, v in preset.state_dict().items()} == theirs  # the paper preset is the release


def _oracle(design_dir, name):
    from safetensors.torch import load_file

    folder = design_dir / "official-forward"
    if not (folder / f"{name}.safetensors").is_file():
        pytest.skip(f"oracle {name} not found in {folder}")
    meta = json.loads((folder / f"{name}.json").read_text())
    tensors = load_file(str(folder / f"{name}.safetensors"))
    state = {k[len("state_dict."):]: v for k, v in tensors.items() if k.startswith("state_dict.")}
    model = load_model({"name": meta["class"], "args": meta["args"]}).eval()
    model.load_state_dict(state, strict=True)
    return model, tensors


@pytest.mark.usefixtures("one_torch_thread")
def test_encoder_reproduces_the_official_oracle(design_dir):
    model, t = _oracle(design_dir, "ss_vae_enc")
    with torch.no_grad():
        out = model(t["input.x"])
    d_mean = (out.mean - t["output"]).abs().max().item()
    d_logvar = (out.logvar - t["output.logvar"]).abs().max().item()
    print(f"ss_vae_enc: max |diff| mean {d_mean:.2e}, logvar {d_logvar:.2e}")
    assert torch.equal(out.latent, out.mean)
    assert d_mean <= 1e-5 and d_logvar <= 1e-5


@pytest.mark.usefixtures("one_torch_thread")
def test_decoder_reproduces_the_official_oracle(design_dir):
    model, t = _oracle(design_dir, "ss_vae_dec")
    with torch.no_grad():
        out = model(t["input.x"])
    diff = (out - t["output"]).abs().max().item()
    print(f"ss_vae_dec: max |diff| logits {diff:.2e}")
    assert out.shape == t["output"].shape and diff <= 1e-5


def test_official_builder_refuses_what_it_cannot_build():
    with pytest.raises(ValueError, match="norm_type"):
        load_model({"name": "SparseStructureEncoder", "args": {**OFFICIAL_ARGS["SparseStructureEncoder"], "norm_type": "group"}})
    with pytest.raises(ValueError, match="unsupported official args"):
        load_model({"name": "SparseStructureDecoder", "args": {**OFFICIAL_ARGS["SparseStructureDecoder"], "attn": True}})
    with pytest.raises(ValueError, match="lack"):
        load_model({"name": "SparseStructureDecoder", "args": {"out_channels": 1}})


def test_pixel_shuffle_places_channel_blocks_as_sub_voxels():
    x = torch.randn(2, 3 * 8, 4, 5, 6)
    y = pixel_shuffle_3d(x, 2)
    assert y.shape == (2, 3, 8, 10, 12)
    for c, i, j, k in [(0, 0, 0, 0), (1, 1, 0, 1), (2, 1, 1, 0), (2, 0, 1, 1)]:
        src = x[:, c * 8 + i * 4 + j * 2 + k]  # (B, X, Y, Z)
        assert torch.equal(y[:, c, i::2, j::2, k::2], src)
    with pytest.raises(ValueError, match="divisible"):
        pixel_shuffle_3d(torch.zeros(1, 7, 2, 2, 2), 2)


def test_fresh_resblock_is_the_identity_and_trains():
    block = ResBlock3d(4)
    x = torch.randn(2, 4, 6, 6, 6)
    assert torch.equal(block(x), x)
    block(x).square().sum().backward()
    assert block.conv2.weight.grad.abs().sum() > 0  # zero-initialised, not frozen


def test_shapes_sampling_and_checkpointing():
    torch.manual_seed(0)
    enc, dec = build("ss_vae_encoder", "tiny"), build("ss_vae_decoder", "tiny")
    assert isinstance(enc, SSVAEEncoder) and isinstance(dec, SSVAEDecoder)
    x = (torch.rand(2, 1, 16, 16, 16) > 0.5).float()
    out = enc(x)
    assert out.mean.shape == out.logvar.shape == (2, 8, 4, 4, 4) and torch.equal(out.latent, out.mean)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    s1, s2 = enc(x, sample_posterior=True, generator=g1), enc(x, sample_posterior=True, generator=g2)
    assert torch.equal(s1.latent, s2.latent) and not torch.equal(s1.latent, s1.mean)
    z, mean, logvar = s1  # unpacks like the official return_raw triple
    assert torch.allclose((z - mean) / torch.exp(0.5 * logvar), (s1.latent - s1.mean) / torch.exp(0.5 * s1.logvar))
    assert dec(out.mean).shape == (2, 1, 16, 16, 16)
    with pytest.raises(ValueError, match="divisible"):
        enc(torch.zeros(1, 1, 10, 10, 10))
    with pytest.raises(ValueError, match="takes"):
        dec(torch.zeros(1, 3, 4, 4, 4))
    # checkpointed blocks give the same gradients
    grads = []
    for flag in (False, True):
        enc.zero_grad()
        enc.set_grad_checkpointing(flag)
        enc(x).mean.square().sum().backward()
        grads.append(enc.input_layer.weight.grad.clone())
    assert torch.allclose(grads[0], grads[1], atol=1e-6)
