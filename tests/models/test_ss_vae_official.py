"""``load_model({"name": name, "args": args})`` covers every released TRELLIS.2 network except the flows: the SS VAE
(TRELLIS v1) and the four SC-VAE classes, each with the official state-dict names and shapes."""

from __future__ import annotations

import json

import pytest
import torch

from trellis2.models import load_model

_CNX = ["SparseConvNeXtBlock3d"] * 5
_ENC = {"model_channels": [64, 128, 256, 512, 1024], "latent_channels": 32, "num_blocks": [0, 4, 8, 16, 4],
        "block_type": _CNX, "down_block_type": ["SparseResBlockS2C3d"] * 4,
        "block_args": [{"use_checkpoint": True}] * 2 + [{"use_checkpoint": False}] * 3, "use_fp16": True}
_DEC = {"model_channels": [1024, 512, 256, 128, 64], "latent_channels": 32, "num_blocks": [4, 16, 8, 4, 0],
        "block_type": _CNX, "up_block_type": ["SparseResBlockC2S3d"] * 4,
        "block_args": [{"use_checkpoint": False}] * 3 + [{"use_checkpoint": True}] * 2, "use_fp16": True}
# released configurations (configs/scvae/*_next_dc_f16c32_fp16.json, TRELLIS v1 ss_*_conv3d_16l8_fp16.json)
RELEASED = {
    "shape_vae_next_dc_f16c32_fp16:encoder:FlexiDualGridVaeEncoder": _ENC,
    "shape_vae_next_dc_f16c32_fp16:decoder:FlexiDualGridVaeDecoder": {"resolution": 256, **_DEC},
    "tex_vae_next_dc_f16c32_fp16:encoder:SparseUnetVaeEncoder": {"in_channels": 6, **_ENC},
    "tex_vae_next_dc_f16c32_fp16:decoder:SparseUnetVaeDecoder": {"out_channels": 6, **_DEC, "pred_subdiv": False},
    "trellis_v1_ss_vae_conv3d_16l8_fp16:encoder:SparseStructureEncoder": {
        "in_channels": 1, "latent_channels": 8, "num_res_blocks": 2, "num_res_blocks_middle": 2,
        "channels": [32, 128, 512], "use_fp16": True},
    "trellis_v1_ss_vae_conv3d_16l8_fp16:decoder:SparseStructureDecoder": {
        "out_channels": 1, "latent_channels": 8, "num_res_blocks": 2, "num_res_blocks_middle": 2,
        "channels": [512, 128, 32], "use_fp16": True},
}


@pytest.fixture(scope="module")
def official(design_dir):
    return json.loads((design_dir / "official-state-dicts.json").read_text())


def test_every_released_non_flow_network_is_covered(official):
    non_flow = {k for k in official if ":denoiser:" not in k}
    assert non_flow == set(RELEASED)


@pytest.mark.parametrize("key", sorted(RELEASED))
def test_built_at_the_released_args_has_the_official_state_dict(official, key):
    cls_name = key.rsplit(":", 1)[1]
    with torch.device("meta"):
        model = load_model({"name": cls_name, "args": RELEASED[key]})
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: list(v) for k, v in official[key]["state_dict"].items()}
    assert set(ours) == set(theirs), (sorted(set(ours) - set(theirs))[:5], sorted(set(theirs) - set(ours))[:5])
    bad = [(k, ours[k], theirs[k]) for k in ours if ours[k] != theirs[k]]
    assert not bad, bad[:5]
    assert sum(p.numel() for p in model.parameters()) == official[key]["num_params"]


def test_scvae_builders_map_the_options():
    from trellis2.models.scvae import MaterialDecoder, SCVAEDecoder, ShapeDecoder

    small = {"model_channels": [16, 32], "latent_channels": 8, "num_blocks": [1, 1],
             "block_args": [{"use_checkpoint": True}, {"use_checkpoint": False}]}
    with torch.device("meta"):
        enc = load_model({"name": "SparseUnetVaeEncoder", "args": {"in_channels": 6, **small}})
        shape = load_model({"name": "FlexiDualGridVaeDecoder", "args": {"resolution": 64, "voxel_margin": 0.25, **small}})
        tex = load_model({"name": "SparseUnetVaeDecoder", "args": {"out_channels": 6, "pred_subdiv": False, **small}})
        generic = load_model({"name": "SparseUnetVaeDecoder", "args": {"out_channels": 3, **small}})
    assert [b.use_checkpoint for b in enc.blocks[0]] == [True, True]
    assert [b.use_checkpoint for b in enc.blocks[1]] == [False]
    assert isinstance(shape, ShapeDecoder) and shape.resolution == 64 and shape.voxel_margin == 0.25
    assert isinstance(tex, MaterialDecoder) and not tex.predict_subdivision
    assert type(generic) is SCVAEDecoder and generic.predict_subdivision and generic.out_channels == 3
    with pytest.raises(ValueError, match="block_type"):
        load_model({"name": "SparseUnetVaeEncoder", "args": {"in_channels": 6, **small, "block_type": "SparseResBlock3d"}})
    with pytest.raises(ValueError, match="resolution"):
        load_model({"name": "FlexiDualGridVaeDecoder", "args": small})
    with pytest.raises(ValueError, match="unsupported official args"):
        load_model({"name": "FlexiDualGridVaeEncoder", "args": {**small, "in_channels": 6}})
