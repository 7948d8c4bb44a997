"""Parameter counts and official state-dict compatibility of the SC-VAE (built on the meta device)."""

from __future__ import annotations

import json

import pytest
import torch

from trellis2.models import build
from trellis2.models.scvae import MaterialDecoder, SCVAEEncoder, ShapeDecoder
from trellis2.models.scvae.official import map_official_state_dict
from trellis2.registry import MODELS

OFFICIAL_KEYS = {
    "encoder": "shape_vae_next_dc_f16c32_fp16:encoder:FlexiDualGridVaeEncoder",
    "material_encoder": "tex_vae_next_dc_f16c32_fp16:encoder:SparseUnetVaeEncoder",
    "shape_decoder": "shape_vae_next_dc_f16c32_fp16:decoder:FlexiDualGridVaeDecoder",
    "material_decoder": "tex_vae_next_dc_f16c32_fp16:decoder:SparseUnetVaeDecoder",
}


def _meta(preset: str, part: str):
    with torch.device("meta"):
        return build("scvae_" + part, preset)


def _count(m) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize(
    "part, expected",
    [("encoder", 354_385_392), ("shape_decoder", 474_231_463), ("material_decoder", 474_216_006)],
)
def test_paper_parameter_counts(part, expected):
    assert _count(_meta("paper", part)) == expected


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_cpu_presets_are_in_the_1_to_15M_range(preset):
    enc, dec = _meta(preset, "encoder"), _meta(preset, "shape_decoder")
    assert 1e6 <= _count(enc) <= 15e6 and 1e6 <= _count(dec) <= 15e6
    # Same topology as the paper config: 4 ×2 levels.
    assert enc.downsample_factor == 16 and dec.num_levels == 4


@pytest.fixture(scope="module")
def official(design_dir):
    return json.loads((design_dir / "official-state-dicts.json").read_text())


@pytest.mark.parametrize("part, official_key", [
    ("encoder", "encoder"), ("encoder", "material_encoder"),
    ("shape_decoder", "shape_decoder"), ("material_decoder", "material_decoder"),
])
def test_state_dict_matches_official_names_and_shapes(official, part, official_key):
    entry = official[OFFICIAL_KEYS[official_key]]
    ours = {k: list(v.shape) for k, v in _meta("paper", part).state_dict().items()}
    theirs = {k: list(v) for k, v in entry["state_dict"].items()}
    assert set(ours) == set(theirs), (sorted(set(ours) - set(theirs))[:5], sorted(set(theirs) - set(ours))[:5])
    bad = [k for k in ours if ours[k] != theirs[k]]
    assert not bad, [(k, ours[k], theirs[k]) for k in bad[:5]]
    assert sum(torch.Size(s).numel() for s in theirs.values()) == entry["num_params"]


def test_official_file_is_placed_under_the_right_prefix(official):
    targets = {"encoder": _meta("paper", "encoder"), "decoder": _meta("paper", "shape_decoder")}
    for key, prefix in (("encoder", "encoder"), ("shape_decoder", "decoder")):
        fake = {k: torch.empty(v, device="meta") for k, v in official[OFFICIAL_KEYS[key]]["state_dict"].items()}
        mapped = map_official_state_dict(fake, targets)
        assert set(mapped) == {f"{prefix}.{k}" for k in fake}
    # A material decoder file lacks to_subdiv and is a subset of the shape decoder: it still maps to decoder.
    fake = {k: torch.empty(v, device="meta") for k, v in official[OFFICIAL_KEYS["material_decoder"]]["state_dict"].items()}
    assert all(k.startswith("decoder.") for k in map_official_state_dict(fake, targets))
    with pytest.raises(ValueError, match="match none"):
        map_official_state_dict({"not.a.key": torch.zeros(1)}, targets)


def test_models_are_registered():
    assert MODELS.get("scvae_encoder") is SCVAEEncoder
    assert MODELS.get("scvae_shape_decoder") is ShapeDecoder
    assert MODELS.get("scvae_material_decoder") is MaterialDecoder
