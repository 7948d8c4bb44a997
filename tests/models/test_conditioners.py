"""Image conditioners: tiny random DINOv3 / DINOv2 configs saved with ``save_pretrained`` and loaded back
through the production path (local directory, ``local_files_only``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import transformers
from PIL import Image

from trellis2.models.conditioners import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    ConditionerWeightsNotFoundError,
    DinoV2Conditioner,
    DinoV3Conditioner,
    build_conditioner,
)
from trellis2.registry import IMAGE_CONDITIONERS

TINY = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, num_register_tokens=4)


@pytest.fixture(scope="module")
def dinov3_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("dinov3_tiny")
    torch.manual_seed(0)
    cfg = transformers.DINOv3ViTConfig(patch_size=16, image_size=512, layerscale_value=1.0, **TINY)
    transformers.DINOv3ViTModel(cfg).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def dinov2_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("dinov2_tiny")
    torch.manual_seed(0)
    cfg = transformers.Dinov2WithRegistersConfig(patch_size=14, image_size=518, **TINY)
    transformers.Dinov2WithRegistersModel(cfg).save_pretrained(d)
    return d


def _layer_normed(tokens: torch.Tensor) -> None:
    assert torch.allclose(tokens.mean(-1), torch.zeros(()), atol=1e-5)
    assert torch.allclose(tokens.var(-1, unbiased=False), torch.ones(()), atol=0.05)


def test_registry_names():
    assert IMAGE_CONDITIONERS.get("dinov3") is DinoV3Conditioner
    assert IMAGE_CONDITIONERS.get("dinov2") is DinoV2Conditioner


def test_dinov3_keeps_every_token_at_512_and_layer_norms(dinov3_dir):
    cond = build_conditioner({"name": "dinov3", "model": str(dinov3_dir)})
    x = torch.rand(2, 3, 512, 512)
    out = cond(x)
    assert cond.num_tokens() == 1029
    assert out.shape == (2, 1 + 4 + 32 * 32, 32)
    _layer_normed(out)


def test_dinov3_is_all_layers_without_the_final_norm(dinov3_dir):
    """Official: embeddings + RoPE + all layers, the model's final norm skipped, F.layer_norm on top, on
    ImageNet-normalised input; eval mode (no RoPE augmentation) even when the system is in train mode."""
    cond = DinoV3Conditioner(str(dinov3_dir), image_size=64)
    ref_model = transformers.DINOv3ViTModel.from_pretrained(str(dinov3_dir), local_files_only=True).eval()
    with torch.no_grad():
        ref_model.norm.weight.mul_(3.0).add_(0.5)  # a non-trivial final norm: it must not matter
    x = torch.rand(1, 3, 64, 64)
    xn = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        ref = ref_model(pixel_values=xn, output_hidden_states=True)
    last = ref.hidden_states[-1]
    expected = torch.nn.functional.layer_norm(last, last.shape[-1:])
    cond.train()  # a training system puts its children in train mode
    assert not cond.backbone.training
    got = cond(x)
    assert torch.allclose(got, expected, atol=1e-5)
    normed = torch.nn.functional.layer_norm(ref.last_hidden_state, last.shape[-1:])
    assert not torch.allclose(got, normed, atol=1e-3)  # the final norm (with affine) is really skipped
    assert not any(p.requires_grad for p in cond.parameters())


def test_dinov3_tensor_input_is_used_at_its_own_size(dinov3_dir):
    cond = DinoV3Conditioner(str(dinov3_dir), image_size=512)
    assert cond(torch.rand(1, 3, 64, 32)).shape == (1, 5 + 4 * 2, 32)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        cond(torch.rand(1, 3, 50, 64))


def test_pil_input_is_lanczos_resized(dinov3_dir):
    cond = DinoV3Conditioner(str(dinov3_dir), image_size=64)
    rng = np.random.default_rng(0)
    arr = rng.integers(0, 256, size=(100, 80, 3), dtype=np.uint8)
    x = cond.prepare_images([Image.fromarray(arr)])
    ref = np.asarray(Image.fromarray(arr).resize((64, 64), Image.Resampling.LANCZOS), dtype=np.float32) / 255
    assert x.shape == (1, 3, 64, 64)
    assert torch.allclose(x[0].permute(1, 2, 0), torch.from_numpy(ref))
    assert torch.allclose(cond([Image.fromarray(arr)]), cond(x))


def test_dinov2_with_registers_option(dinov2_dir):
    cond = build_conditioner({"name": "dinov2", "model": str(dinov2_dir)})
    assert cond.image_size == 518 and cond.num_tokens() == 1374
    out = cond(torch.rand(1, 3, 518, 518))
    assert out.shape == (1, 1374, 32)
    _layer_normed(out)


def test_missing_directory_names_where_to_put_the_model(tmp_path):
    missing = tmp_path / "no_such_dir"
    with pytest.raises(ConditionerWeightsNotFoundError) as err:
        DinoV3Conditioner(str(missing))
    msg = str(err.value)
    assert str(missing) in msg and "facebook/dinov3-vitl16-pretrain-lvd1689m" in msg
    assert "models--facebook--dinov3-vitl16-pretrain-lvd1689m" in msg


def test_repo_id_not_in_cache_is_not_downloaded(tmp_path):
    with pytest.raises(ConditionerWeightsNotFoundError) as err:
        DinoV3Conditioner("facebook/dinov3-vitl16-pretrain-lvd1689m", cache_dir=str(tmp_path))
    msg = str(err.value)
    assert str(tmp_path / "models--facebook--dinov3-vitl16-pretrain-lvd1689m") in msg
    assert "gated" in msg


def test_directory_without_config_fails_clearly(tmp_path):
    with pytest.raises(ConditionerWeightsNotFoundError, match="no config.json"):
        DinoV2Conditioner(str(tmp_path))


def test_random_init_builds_the_configured_backbone_and_excludes_weights(tmp_path):
    cfg = dict(patch_size=16, image_size=32, **TINY)
    a = DinoV3Conditioner(image_size=32, random_init=cfg)
    b = DinoV3Conditioner(image_size=32, random_init=cfg)
    x = torch.rand(1, 3, 32, 32)
    assert a(x).shape == (1, 5 + 4, 32)
    assert torch.equal(a(x), b(x))  # seeded: the same backbone every time
    with pytest.raises(ValueError, match="not both"):
        DinoV3Conditioner(str(tmp_path), random_init=cfg)
