"""Overfitting: the tiny sparse-structure VAE reconstructs the 64³ occupancy of every shared mesh.

Each mesh of ``../shared/assets/meshes`` is converted with :func:`trellis2.ovoxel.mesh_to_ovoxel` at 64
(its voxels are the occupancy), the ``tiny`` presets are trained through the ``ss_vae`` system's own
loss with two non-default options (``loss.type: dice_bce`` = soft Dice over the batch + mean BCE, with
1e-3·KL; ``sample_posterior=False``: the posterior mean is decoded in training, the latent the evaluation
decodes), and every mesh's decoded occupancy (posterior mean, ``logit > 0``) of the *full* 64³ grid must
reach IoU ≥ 0.95 with its input. Prints the per-mesh IoU (``pytest -s``) and the figures of each
evaluation.

Recipe. The networks are fully convolutional, so they train on random 32³ crops (offsets on the ×4
latent grid) of two meshes per step and are evaluated on the whole grids: a crop step costs ~1/8 of a
64³ step, and the fit is limited by the number of optimizer steps, not by the voxels seen per step.
After the first evaluation a mesh is drawn with a weight ∝ max(1 − IoU, 0.02)² of its last evaluation,
so the worst meshes get most of the steps.

Measured on 1 core of a busy 2-core machine (three jobs on it), the 15 meshes: this recipe passes,
min 0.9594 (bunny) / mean 0.9821 after 4250 steps, 1506 s of training (1521 s with the voxelisation);
soup (100 random triangles crossing the cube, 26 % of the cells occupied) 0.9694. The minimum was soup
until step 3500 (0.7577 at 1250, 0.8040 at 2250, 0.9236 at 3500). The former recipe (soft Dice alone,
a posterior sample with fresh noise, every mesh once per epoch) reached min 0.768 (soup) / mean 0.941
after 4000 steps (966 s); with ``dice_bce``, the posterior mean and a weight ∝ max(1 − IoU, 0.02)
(not squared) min 0.779 / mean 0.924 after 1750 steps (654 s), the minimum then rising ~0.006 per 250
steps. Soup alone (``dice_bce``, mean, 500 steps) reaches 0.908: the tiny networks can fit it; what held
it back was its share of the steps. A wider coarse level (encoder 8, 16, 64 / decoder 64, 16, 8) fitted
soup alone no better (0.861 after 500 steps) at ~1.2–2× the step cost, so the ``tiny`` preset is kept.
On soup, fuze and fandisk (IoU of each after 500 steps): Dice with posterior noise 0.639 / 0.777 / 0.734;
``dice_bce`` with noise 0.688 / 0.832 / 0.836; Dice on the mean 0.677 / 0.846 / 0.824; ``dice_bce`` on the
mean 0.670 / 0.823 / 0.808 (0.786 / 0.942 / 0.941 after 1000); a Lovász hinge on the mean stayed in the
dead state (0.269 / 0.020 / 0.043); Dice at lr 1e-2 (200-step warm-up) 0.549 / 0.677 / 0.535.

Earlier measurements (soft Dice, posterior noise), 1 core, 4 meshes, mean IoU: 300 steps of 32³ crops
0.78 in 150 s; 80 steps of full 64³ grids 0.59 in 224 s. A full 64³ step costs 3.2 s per grid at batch 1
(PyTorch's CPU heuristic sends the 16³ and 32³ convolutions of a single grid to its slow non-oneDNN
kernel) and 1.6 s per grid at batch 2. Without a warm-up, AdamW lr ≥ 3e-3 drives the soft Dice into a
dead state (logits of one sign everywhere, IoU = occupied fraction), with or without posterior noise and
with a −3 output-bias initialisation; lr 1e-3 does not. On soup + bunny (500 steps, IoU of each): lr 1e-3
0.65 / 0.70, lr 3e-3 after a 200-step warm-up 0.77 / 0.83, lr 6e-3 after 300 steps 0.76 / 0.82. A cosine
decay of the lr to 0 over 4000 steps ended where the constant lr did (min 0.756 / mean 0.945, 846 s).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from trellis2.data.occupancy import dense_occupancy, occupancy_cells
from trellis2.models.presets import preset_kwargs
from trellis2.ovoxel import mesh_to_ovoxel
from trellis2.ovoxel.asset import load_asset
from trellis2.systems.ss_vae import SSVAESystem, occupancy_iou

GRID = 64
CROP = 32            # training crop edge: a multiple of the ×4 latent downsampling
BATCH = 2            # ≥ 2 grids per step: PyTorch's CPU heuristic then runs every 3D conv on oneDNN
LR = 3e-3            # AdamW, reached by a linear warm-up over WARMUP steps (from lr/WARMUP), then constant
WARMUP = 200
LOSS = {"type": "dice_bce", "kl": 1e-3}
SAMPLE_POSTERIOR = False  # train on the posterior mean, the latent the evaluation decodes
MAX_STEPS = 5000
EVAL_EVERY = 250     # evaluate the full grids every EVAL_EVERY steps; stop once every mesh is at TARGET
TARGET = 0.95
FLOOR = 0.02         # sampling weight of a mesh ∝ max(1 − IoU, FLOOR)² at the last evaluation
MESH_SUFFIXES = (".glb", ".obj", ".ply", ".stl")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def occupancies(shared_meshes):
    names, cells = [], []
    for path in sorted(shared_meshes.iterdir()):
        if path.suffix.lower() not in MESH_SUFFIXES:
            continue
        asset = load_asset(path)
        ov = mesh_to_ovoxel(np.asarray(asset.vertices), np.asarray(asset.faces), GRID)
        names.append(path.stem)
        cells.append(occupancy_cells(ov.coords, GRID, GRID))
    assert names, f"no meshes in {shared_meshes}"
    return names, dense_occupancy(cells, GRID)


def _ious(system: SSVAESystem, x: torch.Tensor) -> torch.Tensor:
    system.eval()
    # two grids per call: at batch 1 the coarse convolutions take PyTorch's slow non-oneDNN CPU kernel
    iou = torch.cat([occupancy_iou(system.reconstruct(x[i : i + 2]), x[i : i + 2] > 0.5)
                     for i in range(0, x.shape[0], 2)])
    system.train()
    return iou


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_tiny_ss_vae_overfits_every_shared_mesh(occupancies):
    names, x = occupancies
    torch.manual_seed(0)
    model = {"encoder": {"name": "ss_vae_encoder", **preset_kwargs("ss_vae_encoder", "tiny")},
             "decoder": {"name": "ss_vae_decoder", **preset_kwargs("ss_vae_decoder", "tiny")}}
    system = SSVAESystem(model, loss=LOSS, sample_posterior=SAMPLE_POSTERIOR)
    opt = torch.optim.AdamW(system.parameters(), lr=LR, weight_decay=0.0)
    warmup = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / WARMUP))
    order, noise = torch.Generator().manual_seed(0), torch.Generator().manual_seed(1)
    start, queue, step = time.perf_counter(), [], 0
    print(f"\ntiny SS VAE on {len(names)} meshes, {CROP}³ crops of {BATCH} grids per step:")
    iou = torch.zeros(len(names))
    while step < MAX_STEPS:
        if len(queue) < BATCH:  # every mesh once per epoch until the first evaluation, then the worst most often
            if step < EVAL_EVERY:
                queue += torch.randperm(len(names), generator=order).tolist()
            else:
                weight = (1.0 - iou).clamp_min(FLOOR) ** 2
                queue += torch.multinomial(weight, len(names), replacement=True, generator=order).tolist()
        pick, queue = queue[:BATCH], queue[BATCH:]
        o = (torch.randint(0, (GRID - CROP) // 4 + 1, (3,), generator=order) * 4).tolist()
        crop = x[pick][:, :, o[0] : o[0] + CROP, o[1] : o[1] + CROP, o[2] : o[2] + CROP]
        loss = system.compute_losses({"occupancy": crop}, train=True, generator=noise)["loss"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(system.parameters(), 1.0)
        opt.step()
        warmup.step()
        step += 1
        if step % EVAL_EVERY == 0:
            iou = _ious(system, x)
            print(f"  step {step:5d} ({time.perf_counter() - start:.0f} s): IoU min {float(iou.min()):.4f} "
                  f"({names[int(iou.argmin())]}) mean {float(iou.mean()):.4f}, {int((iou >= TARGET).sum())} of "
                  f"{len(names)} ≥ {TARGET}", flush=True)
            if float(iou.min()) >= TARGET:
                break
    print(f"IoU per mesh at {GRID}³ after {step} steps ({time.perf_counter() - start:.0f} s):")
    for name, v, n in zip(names, iou.tolist(), x.flatten(1).sum(1).long().tolist()):
        print(f"  {name:20s} {v:.4f}  ({n} cells)")
    assert float(iou.min()) >= TARGET, dict(zip(names, [round(v, 4) for v in iou.tolist()]))
