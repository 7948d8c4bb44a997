"""Overfitting the image-conditioned SS flow on 4 synthetic assets (``pytest -s`` prints the IoU matrix).

Four procedural assets are prepared into shards with rendered views (O-Voxels at 32³, 4 views of 64 px);
their 16³ occupancies (unique(coords // 2)) are fitted by a tiny SS VAE (×4: 8 × 4³ latents), whose
normalised latents a tiny SS flow learns conditioned on a tiny random DINOv3's tokens of the official
crop of each view. Generating with the official SS sampler (12 Euler steps, CFG 7.5, rescale 0.7, interval
[0.6, 1], rescale_t 5) from a training view of each asset must give an occupancy with IoU ≥ 0.8 against
that asset and a lower IoU against each of the other three: the condition is used.
"""

from __future__ import annotations

import time

import pytest
import torch
import torch.nn.functional as F
import transformers
from safetensors.torch import save_file

from trellis2.data import format as fmt
from trellis2.data.occupancy import dense_occupancy, occupancy_cells
from trellis2.data.prepare import PrepareConfig, prepare
from trellis2.data.shards import list_shards
from trellis2.data.stream import SkipStats, iter_shard_samples
from trellis2.data.synthetic import write_synthetic_assets
from trellis2.data.views import ViewSampler
from trellis2.models import build
from trellis2.models.presets import preset_kwargs
from trellis2.ovoxel import from_bytes
from trellis2.systems.flow import FlowInputs
from trellis2.systems.ss_flow import SSFlowSystem
from trellis2.systems.ss_vae import occupancy_iou

pytestmark = pytest.mark.usefixtures("one_torch_thread")

NUM_ASSETS, NUM_VIEWS, RES, GRID, VIEW_PX = 4, 4, 32, 16, 64
VAE_STEPS, FLOW_STEPS, WIDTH = 200, 900, 128


def _assets(tmp_path):
    """(occupancies (4, 1, 16, 16, 16), raw shard samples) of 4 synthetic assets with rendered views."""
    write_synthetic_assets(tmp_path / "assets", NUM_ASSETS, 0, None)
    prepare(PrepareConfig(inputs=[str(tmp_path / "assets")], output=str(tmp_path / "shards"), resolutions=[RES],
                          num_views=NUM_VIEWS, view_size=VIEW_PX, material=False, store_mesh=False,
                          val_fraction=0.0, progress=False))
    raws = sorted(iter_shard_samples([str(p) for p in list_shards(tmp_path / "shards", "train")], SkipStats()),
                  key=lambda r: r["__key__"])
    cells = [occupancy_cells(from_bytes(r[fmt.ovoxel_field(RES)]).coords, RES, GRID) for r in raws]
    return dense_occupancy(cells, GRID), raws


def _fit_ss_vae(occ):
    """A tiny SS VAE fitted to the occupancies (posterior-mean autoencoder, BCE)."""
    torch.manual_seed(0)
    enc, dec = build("ss_vae_encoder", "tiny"), build("ss_vae_decoder", "tiny")
    opt = torch.optim.AdamW([*enc.parameters(), *dec.parameters()], lr=1e-2, weight_decay=0.0)
    for _ in range(VAE_STEPS):
        z = enc(occ).mean
        loss = F.binary_cross_entropy_with_logits(dec(z), occ, pos_weight=torch.tensor(3.0)) + 1e-4 * z.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        z = enc.eval()(occ).mean
        recon = dec.eval()(z) > 0
    return enc, dec, z, occupancy_iou(recon, occ > 0.5)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # ~6 CPU-minutes: twice that on a loaded machine would pass the 600 s default
def test_tiny_ss_flow_overfits_four_assets_and_uses_the_condition(tmp_path):
    start = time.perf_counter()
    occ, raws = _assets(tmp_path)
    enc, dec, z, vae_iou = _fit_ss_vae(occ)
    assert bool((vae_iou > 0.9).all()), f"the tiny SS VAE did not fit the occupancies: {vae_iou.tolist()}"
    save_file(enc.state_dict(), str(tmp_path / "enc.safetensors"))
    save_file(dec.state_dict(), str(tmp_path / "dec.safetensors"))
    dino = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
            "num_register_tokens": 4, "patch_size": 16, "image_size": VIEW_PX}
    transformers.DINOv3ViTModel(transformers.DINOv3ViTConfig(**dino)).save_pretrained(tmp_path / "dino")

    torch.manual_seed(0)
    system = SSFlowSystem(
        {"name": "ss_flow", **dict(preset_kwargs("ss_flow", "tiny"), resolution=GRID // 4, cond_channels=32,
                                   model_channels=WIDTH)},
        conditioner={"name": "dinov3", "model": str(tmp_path / "dino"), "image_size": VIEW_PX},
        ss_vae={"encoder": {"name": "ss_vae_encoder", **preset_kwargs("ss_vae_encoder", "tiny")},
                "decoder": {"name": "ss_vae_decoder", **preset_kwargs("ss_vae_decoder", "tiny")},
                "encoder_weights": str(tmp_path / "enc.safetensors"),
                "decoder_weights": str(tmp_path / "dec.safetensors")},
        latent_stats={"mean": z.mean((0, 2, 3, 4)).tolist(), "std": z.std((0, 2, 3, 4)).tolist()},
        timestep_sampler={"name": "logit_normal", "mean": 1.0, "std": 1.0}, p_uncond=0.1,
        sampler={"name": "euler", "steps": 12, "guidance_strength": 7.5, "guidance_rescale": 0.7,
                 "guidance_interval": [0.6, 1.0], "rescale_t": 5.0},
    )
    # every (asset, view) pair, the official training crop, through the system's own input path
    views = ViewSampler(VIEW_PX, random_view=False)
    images = torch.stack([views(r, v)[1] for r in raws for v in range(NUM_VIEWS)])
    batch = {"occupancy": occ.repeat_interleave(NUM_VIEWS, 0), "image": images}
    with torch.no_grad():
        inputs = system.flow_inputs(batch)  # x0: frozen encoder + normalisation; cond: frozen conditioner
    assert inputs.cond.shape == (NUM_ASSETS * NUM_VIEWS, 1 + 4 + (VIEW_PX // 16) ** 2, 32)

    opt = torch.optim.AdamW(system.model.parameters(), lr=3e-3, betas=(0.9, 0.95), weight_decay=0.0)
    gen = torch.Generator().manual_seed(0)
    system.train()
    for _ in range(FLOW_STEPS):
        # each step: every asset twice, each time with a random one of its views
        idx = (torch.arange(NUM_ASSETS) * NUM_VIEWS + torch.randint(0, NUM_VIEWS, (2, NUM_ASSETS), generator=gen)).flatten()
        loss = system.flow_loss(FlowInputs(inputs.x0[idx], inputs.cond[idx]), gen, train=True)["loss"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(system.model.parameters(), 1.0)
        opt.step()

    system.eval()
    cond = inputs.cond.view(NUM_ASSETS, NUM_VIEWS, *inputs.cond.shape[1:])[:, 0]  # view 0 of each asset
    generated = system.generate(cond, generator=torch.Generator().manual_seed(1))
    # iou[i, j]: generated from asset i's view against asset j
    iou = torch.stack([occupancy_iou(generated, occ[j:j + 1].expand_as(occ) > 0.5) for j in range(NUM_ASSETS)], 1)
    print(f"\nSS VAE reconstruction IoU {[round(v, 3) for v in vae_iou.tolist()]}; final flow loss {loss.item():.4f}")
    print("generated-vs-asset IoU (rows: conditioning asset, columns: asset):")
    for i in range(NUM_ASSETS):
        print("  " + "  ".join(f"{v:.3f}" for v in iou[i].tolist()))
    print(f"{time.perf_counter() - start:.1f} s")
    for i in range(NUM_ASSETS):
        assert iou[i, i] >= 0.8, iou
        others = [iou[i, j] for j in range(NUM_ASSETS) if j != i]
        assert all(iou[i, i] > o for o in others), iou
