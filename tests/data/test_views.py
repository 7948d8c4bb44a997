"""Prompt views → conditioning images (official training crop), the latent decoder's view choice, and
pre-computed conditioner features stored next to the data."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import transformers

from trellis2.data import format as fmt
from trellis2.data.datamodules import LatentDecoder
from trellis2.data.latents import LatentDataModule
from trellis2.data.shards import ShardWriter, read_manifest, scan_shards, write_manifest
from trellis2.data.view_features import encode_view_features, view_tokens
from trellis2.data.views import EmptyViewError, ViewSampler, alpha_bbox, crop_view, square_crop_box
from trellis2.models.conditioners import DinoV3Conditioner


def _view(h=60, w=80, box=(10, 20, 30, 50), rgb=(200, 100, 50)):
    """Transparent view with an opaque rectangle rows box[0]:box[1], cols box[2]:box[3]; the
    transparent pixels carry a non-zero colour (premultiplication must remove it)."""
    img = np.zeros((h, w, 4), np.uint8)
    img[..., :3] = 255
    r0, r1, c0, c1 = box
    img[r0:r1, c0:c1, :3] = rgb
    img[r0:r1, c0:c1, 3] = 255
    return img


def test_bbox_and_square_box_follow_the_official_rule():
    img = _view()
    assert alpha_bbox(img[..., 3]) == (30, 10, 49, 19)  # x0, y0, x1, y1 (inclusive)
    # centre (39.5, 14.5), half side max(19, 9) / 2 = 9.5
    assert square_crop_box((30, 10, 49, 19)) == (30, 5, 49, 24)
    img[0, 0, 3] = 1  # alpha > 0 counts in training ...
    assert alpha_bbox(img[..., 3]) == (0, 0, 49, 19)
    assert alpha_bbox(img[..., 3], threshold=0.8 * 255) == (30, 10, 49, 19)  # ... not at inference


def test_crop_is_square_centred_and_premultiplied():
    img = _view(box=(10, 20, 30, 50))  # 10 rows x 20 cols object
    out = crop_view(img, size=19)  # crop side 19 = the resize is the identity
    assert out.shape == (3, 19, 19) and out.dtype == torch.float32
    filled = out.sum(0) > 0
    rows = torch.nonzero(filled.any(1)).flatten()
    cols = torch.nonzero(filled.any(0)).flatten()
    assert cols.min() == 0 and cols.max() == 18  # the long side spans the crop
    assert rows.min() == 5 and rows.max() == 14  # the short side is centred
    assert torch.allclose(out[:, 8, 8], torch.tensor([200, 100, 50]) / 255.0)
    assert out[:, 0, 0].abs().max() == 0  # transparent white became black


def test_crop_resizes_with_lanczos_to_the_target_size():
    from PIL import Image

    img = _view(h=64, w=64, box=(0, 64, 0, 64))
    img[..., :3] = np.random.default_rng(0).integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    out = crop_view(img, size=32)
    box = square_crop_box(alpha_bbox(img[..., 3]))
    ref = Image.fromarray(img, "RGBA").crop(box).resize((32, 32), Image.Resampling.LANCZOS)
    ref = np.asarray(ref, dtype=np.float32) / 255.0
    assert torch.allclose(out, torch.from_numpy(ref[..., :3] * ref[..., 3:]).permute(2, 0, 1), atol=1e-6)


def test_empty_view_fails_clearly():
    with pytest.raises(EmptyViewError, match="alpha > 0"):
        crop_view(np.zeros((8, 8, 4), np.uint8))


def _raw_sample(num_views=4, seed=0):
    rng = np.random.default_rng(seed)
    raw = {"__key__": f"k{seed}", fmt.ss_field("occ"): fmt.encode_npy(np.zeros((4, 4, 4), np.float32))}
    for i in range(num_views):
        r0 = int(rng.integers(0, 20))
        raw[fmt.view_field(i)] = fmt.encode_image(_view(box=(r0, r0 + 10 + 5 * i, 5, 40)))
    return raw


def test_view_sampler_is_uniform_in_training_and_view_zero_in_eval():
    raw = _raw_sample(4)
    train = ViewSampler(16, random_view=True, seed=0)
    picks = [train({**raw, "__epoch__": epoch})[0] for epoch in range(400)]
    counts = np.bincount(picks, minlength=4)
    assert counts.min() > 60  # ~100 each
    # a function of (seed, key, epoch) only: the same sample in the same epoch gets the same view (exact resume)
    assert [train({**raw, "__epoch__": e})[0] for e in range(20)] == picks[:20]
    assert ViewSampler(16, random_view=True, seed=0)({**raw, "__epoch__": 7})[0] == picks[7]
    assert {ViewSampler(16, random_view=False)(raw)[0] for _ in range(5)} == {0}


def test_latent_decoder_image_and_per_view_features_share_the_view():
    raw = _raw_sample(4)
    feats = np.stack([np.full((3, 2), i, np.float32) for i in range(4)])  # view i → all i
    raw[fmt.cond_field("f")] = fmt.encode_npy(feats)
    dec = LatentDecoder(ss="occ", cond="f", image_size=16, random_view=True, seed=1)
    seen = set()
    for epoch in range(40):  # the random view is a function of (seed, key, epoch)
        out = dec({**raw, "__epoch__": epoch})
        v = out["view"]
        seen.add(v)
        assert torch.all(out["cond"] == v)
        expected = crop_view(fmt.decode_image(raw[fmt.view_field(v)]), 16)
        assert torch.equal(out["image"], expected)
    assert len(seen) > 1


@pytest.fixture(scope="module")
def tiny_conditioner(tmp_path_factory):
    d = tmp_path_factory.mktemp("dinov3")
    torch.manual_seed(0)
    cfg = transformers.DINOv3ViTConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                       num_attention_heads=2, num_register_tokens=4, patch_size=16, image_size=32)
    transformers.DINOv3ViTModel(cfg).save_pretrained(d)
    return DinoV3Conditioner(str(d), image_size=32)


def test_precomputed_features_are_the_conditioner_on_the_training_crop(tmp_path, tiny_conditioner):
    src, out = tmp_path / "src", tmp_path / "out"
    raws = [_raw_sample(3, seed=s) for s in range(3)]
    with ShardWriter(src, "train", max_samples=2) as w:
        for raw in raws:
            meta = {"has_ss_occ": True}
            members = {k: v for k, v in raw.items() if not k.startswith("__")}
            members[fmt.META] = fmt.encode_json(meta)
            w.write(raw["__key__"], members, meta)
    write_manifest(src, scan_shards(src).records.values())
    summary = encode_view_features(tiny_conditioner, src, out, "tiny", splits=("train",), progress=False)
    assert summary["samples"] == {"train": 3} and summary["views"] == [3] and summary["tokens"] == 1 + 4 + 4
    rows = read_manifest(out)
    assert len(rows) == 3 and all(r["has_cond_tiny"] and r["has_ss_occ"] for r in rows)
    dm = LatentDataModule(path=str(out), ss="occ", cond="tiny", num_workers=0, val_split=None, max_voxels=8,
                          max_batch_size=3, shuffle_buffer=0)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["cond"].shape == (len(batch["keys"]), 9, 16)
    by_key = {r["__key__"]: r for r in raws}
    for key, view, cond in zip(batch["keys"], batch["views"], batch["cond"]):
        ref = view_tokens(tiny_conditioner, by_key[key])[int(view)]
        assert torch.allclose(cond, ref, atol=2e-3)  # stored as float16
    with pytest.raises(FileExistsError):
        encode_view_features(tiny_conditioner, src, out, "tiny", splits=("train",), progress=False)
