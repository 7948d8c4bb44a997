"""Overfitting the tiny shape and material flows on 4 synthetic assets (``pytest -s`` prints the figures).

Four procedural assets are prepared at 64³ with 2 rendered views each; tiny shape and material SC-VAEs are
fitted to them (8 channels on the 4³ latent grid), and their latents are the flows' data. Both SC-VAEs decode
the posterior mean in training (``sample_posterior=False``): the latent the flows learn. A shape SC-VAE fitted
on posterior samples decoded the mean next to flipping a subdivision decision (smallest coarse |logit| 0.28),
so a small latent error of a generated sample changed the mesh a lot; fitted on the mean its margins are ≈ 4
and its meshes stay within 2 % of the reconstruction MD under latent noise of 0.2 latent standard deviations
(docs/training.md). The condition is a
tiny random DINOv3's tokens of the official crop of each view. The flows train on all 8 (latent, view) pairs
(the shape flow with a cosine-decayed learning rate, on times shifted like the sampler's grid and two copies
of each pair per step; the material flow at a constant learning rate).

* shape: generating on an asset's latent voxels from its training view 0 and decoding with the shape
  SC-VAE (predicted structure and flags) gives a mesh whose mesh distance (MD) to that asset is at most
  3× the SC-VAE's own reconstruction MD and smaller than its MD to each of the other assets;
* material: given the asset's true (normalised) shape latents as ``concat_cond``, the generated material
  latent decoded along the asset's true structure reaches a base-colour PSNR of at least 25 dB on the asset's
  voxels (issue 12), on every asset, and within 2 dB of the SC-VAE's own reconstruction. The material SC-VAE
  is fitted with the tiny generator's learning rate and posterior-mean switch (``trellis2.recipes.train_tiny``:
  lr 1e-3, posterior mean decoded in training) for 400 steps with a cosine decay to 0. The generator's own 250
  constant-lr steps end mid-oscillation: asset 0 landed at 24.3 or 26.9 dB depending on float summation order
  alone. See docs/training.md for the measured recipes.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
import transformers
from safetensors.torch import save_file

from trellis2 import sparse as sp
from trellis2.data.datamodules import OVoxelDecoder, collate_ovoxel, materialize
from trellis2.data.prepare import PrepareConfig, prepare
from trellis2.data.shards import list_shards
from trellis2.data.stream import SkipStats, iter_shard_samples
from trellis2.data.synthetic import write_synthetic_assets
from trellis2.data.views import ViewSampler
from trellis2.metrics.geometry import mesh_distance
from trellis2.models.presets import preset_kwargs
from trellis2.models.scvae import SubdivisionGuide, encode_shape_features
from trellis2.ovoxel import from_bytes, ovoxel_to_mesh
from trellis2.data import format as fmt
from trellis2.recipes.train_tiny import DEFAULT_LR, SYSTEM_OVERRIDES
from trellis2.systems.flow import FlowInputs
from trellis2.systems.scvae import MaterialVAE, ShapeVAE
from trellis2.systems.slat_flow import MaterialFlowSystem, ShapeFlowSystem, attribute_psnr

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]

NUM_ASSETS, NUM_VIEWS, RES, VIEW_PX = 4, 2, 64, 64
SHAPE_VAE_STEPS, MATERIAL_VAE_STEPS, FLOW_STEPS, MD_POINTS = 150, 400, 2500, 10000
MATERIAL_PSNR_DB = 25.0
RESCALE_T = 3.0  # the sampling grid's time shift; the shape flow also trains on times with this shift
SHAPE_FLOW_SEED = 11  # the shape flow's draws: initial weights, training, sampling (+ 1000)
SHAPE_FLOW_REPEATS = 2  # copies of the 8 (latent, view) pairs in each shape-flow step
DINO = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
        "num_register_tokens": 4, "patch_size": 16, "image_size": VIEW_PX}
ENCODER = {"name": "scvae_encoder", **preset_kwargs("scvae_encoder", "tiny")}


def _fit(system, batch, steps: int, lr: float, cosine: bool = False) -> float:
    """``steps`` full-batch AdamW steps at ``lr``, constant or with a cosine decay to 0."""
    opt = torch.optim.AdamW(system.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps) if cosine else None
    for _ in range(steps):
        loss = system.compute_losses(batch, train=True)["loss"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(system.parameters(), 1.0)
        opt.step()
        if sched is not None:
            sched.step()
    return float(loss.detach())


@pytest.fixture(scope="module")
def module_one_thread():
    """One intra-op thread for the module's fixtures too (module fixtures are set up before the function-scoped
    ``one_torch_thread``; the SC-VAE fits dominate this module's time)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def data(tmp_path_factory, module_one_thread):
    """Shards of the 4 assets, their O-Voxel batch, meshes and view images, and the tiny random DINOv3."""
    tmp = tmp_path_factory.mktemp("slat_overfit")
    write_synthetic_assets(tmp / "assets", NUM_ASSETS, 0, None)
    prepare(PrepareConfig(inputs=[str(tmp / "assets")], output=str(tmp / "shards"), resolutions=[RES],
                          num_views=NUM_VIEWS, view_size=VIEW_PX, store_mesh=False, val_fraction=0.0, progress=False))
    raws = sorted(iter_shard_samples([str(p) for p in list_shards(tmp / "shards", "train")], SkipStats()),
                  key=lambda r: r["__key__"])
    assert len(raws) == NUM_ASSETS
    decode = OVoxelDecoder(RES, with_material=True, with_mesh=False)
    batch = materialize(collate_ovoxel([decode(r) for r in raws]))
    meshes = [ovoxel_to_mesh(from_bytes(r[fmt.ovoxel_field(RES)])) for r in raws]  # each asset at 64³
    transformers.DINOv3ViTModel(transformers.DINOv3ViTConfig(**DINO)).save_pretrained(tmp / "dino")
    views = ViewSampler(VIEW_PX, random_view=False)
    images = torch.stack([views(r, v)[1] for r in raws for v in range(NUM_VIEWS)])
    return {"tmp": tmp, "batch": batch, "meshes": meshes, "images": images}


@pytest.fixture(scope="module")
def shape_world(data):
    """The fitted tiny shape SC-VAE (decoder weights on disk) and its latents of the 4 assets."""
    start = time.perf_counter()
    tmp, batch = data["tmp"], data["batch"]
    torch.manual_seed(0)
    shape_vae = ShapeVAE({"encoder": ENCODER, "decoder": {"name": "scvae_shape_decoder", "resolution": RES,
                                                          **preset_kwargs("scvae_shape_decoder", "tiny")}},
                         sample_posterior=False)  # fit the mean: the latent the flow learns (see the module docstring)
    loss = _fit(shape_vae, batch, SHAPE_VAE_STEPS, 5e-3, cosine=True)
    shape_vae.eval()
    with torch.no_grad():
        x = batch["shape"]
        z = shape_vae.encoder(x.replace(encode_shape_features(x.feats[:, :3], x.feats[:, 3:6] > 0.5)),
                              sample_posterior=False).latent
        dec = shape_vae.decoder(z)  # the inference decode: predicted structure
    # per asset, the smallest |logit| of the coarse subdivision (on the latent tokens): how close the decoded
    # structure is to flipping a child of a latent voxel (a small latent error then changes the mesh a lot)
    coarse = dec.subdivision_logits[0].abs()
    margin = [float(coarse[z.coords[:, 0] == b].min()) for b in range(NUM_ASSETS)]
    save_file(shape_vae.decoder.state_dict(), str(tmp / "shape_dec.safetensors"))
    print(f"\nshape SC-VAE: {SHAPE_VAE_STEPS} steps, loss {loss:.4f}; {z.feats.shape[0]} latent tokens; smallest "
          f"|coarse subdivision logit| per asset {np.round(margin, 2).tolist()}; {time.perf_counter() - start:.1f} s")
    return {"shape_z": z}


@pytest.fixture(scope="module")
def material_world(data, shape_world):
    """The fitted tiny material SC-VAE (decoder weights on disk), its latents and subdivision guide."""
    start = time.perf_counter()
    tmp, batch = data["tmp"], data["batch"]
    torch.manual_seed(1)
    material_vae = MaterialVAE({"encoder": ENCODER, "decoder": {"name": "scvae_material_decoder", "out_channels": 6,
                                                                **preset_kwargs("scvae_material_decoder", "tiny")}},
                               **SYSTEM_OVERRIDES["scvae_material_stage1"])  # the tiny generator's switch
    loss = _fit(material_vae, batch, MATERIAL_VAE_STEPS, DEFAULT_LR["scvae_material_stage1"], cosine=True)
    material_vae.eval()
    with torch.no_grad():
        enc = material_vae.encoder(batch["material"], sample_posterior=False)
    assert torch.equal(shape_world["shape_z"].coords, enc.latent.coords)
    save_file(material_vae.decoder.state_dict(), str(tmp / "material_dec.safetensors"))
    print(f"\nmaterial SC-VAE: {MATERIAL_VAE_STEPS} steps, loss {loss:.4f}; {time.perf_counter() - start:.1f} s")
    return {"material_z": enc.latent, "material_guide": SubdivisionGuide.from_encoder(enc)}


def _stats(z: sp.SparseTensor) -> dict:
    return {"mean": z.feats.mean(0).tolist(), "std": z.feats.std(0).tolist()}


def _per_view(z: sp.SparseTensor) -> sp.SparseTensor:
    """Each asset's latent repeated once per view (sample order: asset-major, as the images)."""
    return z.select([i for i in range(z.batch_size) for _ in range(NUM_VIEWS)])


def _common(tmp) -> dict:
    return dict(conditioner={"name": "dinov3", "model": str(tmp / "dino"), "image_size": VIEW_PX},
                p_uncond=0.1, sampler={"name": "euler", "steps": 12, "rescale_t": RESCALE_T})


def _train_flow(system, inputs: FlowInputs, cosine: bool, seed: int = 0) -> float:
    """``FLOW_STEPS`` AdamW steps on ``inputs`` at lr 2e-3, constant or with a cosine decay to 0; times, noise and
    condition dropout drawn from a generator seeded with ``seed``."""
    opt = torch.optim.AdamW(system.model.parameters(), lr=2e-3, betas=(0.9, 0.95), weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=FLOW_STEPS) if cosine else None
    gen = torch.Generator().manual_seed(seed)
    system.train()
    for _ in range(FLOW_STEPS):
        loss = system.flow_loss(inputs, gen, train=True)["loss"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(system.model.parameters(), 1.0)
        opt.step()
        if sched is not None:
            sched.step()
    system.eval()
    return float(loss.detach())


def _repeat(inputs: FlowInputs, k: int) -> FlowInputs:
    """``k`` copies of every (latent, condition) pair in one batch (each copy draws its own time and noise)."""
    n = inputs.x0.batch_size
    return FlowInputs(inputs.x0.select([i for _ in range(k) for i in range(n)]), inputs.cond.repeat(k, 1, 1))


# the module's fixtures (data and the shape SC-VAE fit: ~130 s of one idle core) are set up inside the first
# test's time limit; under a loaded CI machine that passes the 600 s default
@pytest.mark.timeout(1800)
def test_tiny_shape_flow_overfits_four_assets_and_uses_the_condition(data, shape_world):
    start = time.perf_counter()
    tmp, z = data["tmp"], shape_world["shape_z"]
    torch.manual_seed(SHAPE_FLOW_SEED)  # the flow's initial weights
    system = ShapeFlowSystem(
        {"name": "shape_flow", **dict(preset_kwargs("shape_flow", "tiny"), in_channels=8, out_channels=8,
                                      cond_channels=32)},
        scvae={"name": "scvae_shape_decoder", "resolution": RES, **preset_kwargs("scvae_shape_decoder", "tiny")},
        scvae_weights=str(tmp / "shape_dec.safetensors"), latent_stats=_stats(z),
        timestep_sampler={"name": "uniform", "shift": RESCALE_T}, **_common(tmp))
    with torch.no_grad():
        inputs = system.flow_inputs({"latent": _per_view(z), "image": data["images"]})
    loss = _train_flow(system, _repeat(inputs, SHAPE_FLOW_REPEATS), cosine=True, seed=SHAPE_FLOW_SEED)

    view0 = inputs.cond.view(NUM_ASSETS, NUM_VIEWS, *inputs.cond.shape[1:])[:, 0]
    generated = system.sample_latents(z, view0, generator=torch.Generator().manual_seed(SHAPE_FLOW_SEED + 1000))
    gen_meshes, rec_meshes = system.decode_meshes(generated), system.decode_meshes(z)
    gt = [(v.numpy(), f.numpy()) for v, f in data["meshes"]]

    def md(mesh, j):
        return mesh_distance(mesh[0].numpy(), mesh[1].numpy(), *gt[j], n_points=MD_POINTS, seed=j).reported

    recon = [md(rec_meshes[i], i) for i in range(NUM_ASSETS)]
    table = np.array([[md(gen_meshes[i], j) for j in range(NUM_ASSETS)] for i in range(NUM_ASSETS)])
    truth, gen_n = system.normalization.normalize(z), system.normalization.normalize(generated)
    mse = [float((gen_n.feats[sl] - truth.feats[sl]).square().mean()) for sl in z.layout]
    print(f"\nshape flow: final loss {loss:.4f}; generated-to-true latent MSE (normalised) {np.round(mse, 4).tolist()}; "
          f"SC-VAE reconstruction MD (×1e6) {np.round(recon, 2).tolist()}")
    print("generated-vs-asset MD ×1e6 (rows: conditioning asset, columns: asset):")
    for row in table:
        print("  " + "  ".join(f"{v:9.2f}" for v in row))
    print(f"{time.perf_counter() - start:.1f} s")
    for i in range(NUM_ASSETS):
        assert table[i, i] <= 3.0 * recon[i], (i, table, recon)
        assert all(table[i, i] < table[i, j] for j in range(NUM_ASSETS) if j != i), table


# the material SC-VAE fit (~300 s of one idle core; with `-k material` the whole module's set-up) runs inside
# this test's time limit
@pytest.mark.timeout(1800)
def test_tiny_material_flow_reaches_25_db_base_colour_given_the_shape(data, shape_world, material_world):
    start = time.perf_counter()
    tmp, shape_z, z = data["tmp"], shape_world["shape_z"], material_world["material_z"]
    system = MaterialFlowSystem(
        {"name": "material_flow", **dict(preset_kwargs("material_flow", "tiny"), in_channels=16, out_channels=8,
                                         cond_channels=32)},
        scvae={"name": "scvae_material_decoder", "out_channels": 6, **preset_kwargs("scvae_material_decoder", "tiny")},
        scvae_weights=str(tmp / "material_dec.safetensors"), latent_stats=_stats(z), shape_stats=_stats(shape_z),
        **_common(tmp))
    batch = {"latent": _per_view(z), "shape_latent": _per_view(shape_z), "image": data["images"]}
    with torch.no_grad():
        inputs = system.flow_inputs(batch)
    assert inputs.model_kwargs["concat_cond"].feats.shape == (inputs.x0.feats.shape[0], 8)
    loss = _train_flow(system, inputs, cosine=False)

    keep = [i * NUM_VIEWS for i in range(NUM_ASSETS)]  # view 0 of each asset
    kwargs = {"concat_cond": inputs.model_kwargs["concat_cond"].select(keep)}
    generated = system.sample_latents(z, inputs.cond[keep], generator=torch.Generator().manual_seed(1),
                                      model_kwargs=kwargs)
    guide = material_world["material_guide"]
    truth = data["batch"]["material"]
    gen_attrs, rec_attrs = system.decode_materials(generated, guide), system.decode_materials(z, guide)
    target = truth.feats.float() * 0.5 + 0.5  # the asset's voxels, in [0, 1]
    gen_db = [attribute_psnr(gen_attrs.feats[sl, :3], target[sl, :3]) for sl in truth.layout]
    rec_db = [attribute_psnr(rec_attrs.feats[sl, :3], target[sl, :3]) for sl in truth.layout]
    print(f"\nmaterial flow: final loss {loss:.4f}; base-colour PSNR on the asset voxels: generated "
          f"{np.round(gen_db, 2).tolist()} dB, SC-VAE reconstruction {np.round(rec_db, 2).tolist()} dB; "
          f"{time.perf_counter() - start:.1f} s")
    # issue 12's bound on every asset, and the flow reproduces the SC-VAE's own reconstruction (the flow's part)
    assert all(g >= MATERIAL_PSNR_DB for g in gen_db), (gen_db, rec_db)
    assert all(g >= r - 2.0 for g, r in zip(gen_db, rec_db)), (gen_db, rec_db)
