"""Overfitting one 64³ synthetic asset with the tiny shape SC-VAE.

The teacher-forced flags must reach ≥ 0.99 accuracy, and the mesh of a true inference decode
(predicted structure, flags, vertices and split weights) must lie within one voxel (mean two-sided
surface distance) of the O-Voxel round trip of the same asset.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trellis2 import sparse as sp
from trellis2.models.presets import preset_kwargs
from trellis2.systems.scvae import ShapeVAE

RES = 64
STEPS = 80
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.slow
def test_tiny_shape_vae_overfits_one_asset(tmp_path):
    from trellis2.data.synthetic import make_asset
    from trellis2.ovoxel import mesh_to_ovoxel, ovoxel_to_mesh
    from trellis2.ovoxel.asset import load_asset
    from trellis2.ovoxel.distance import hausdorff_distance

    torch.manual_seed(0)
    path = tmp_path / "asset.glb"
    path.write_bytes(make_asset(0, 5, kinds=["primitive"]).glb)  # a capsule, ~8.3 k voxels at 64³
    asset = load_asset(path)
    v, f = np.asarray(asset.vertices), np.asarray(asset.faces)
    ov = mesh_to_ovoxel(v, f, RES)
    rv, rf = ovoxel_to_mesh(ov)
    round_trip = hausdorff_distance(rv.numpy(), rf.numpy(), v, f, samples=20000).mean * RES

    coords = torch.cat([torch.zeros(len(ov.coords), 1, dtype=torch.int32), ov.coords.to(torch.int32)], 1)
    feats = torch.cat([ov.dual_vertices.float(), ov.flags.float()], 1)
    batch = {"shape": sp.SparseTensor(feats, coords), "keys": ["asset"]}
    enc = {"name": "scvae_encoder", **preset_kwargs("scvae_encoder", "tiny")}
    dec = {"name": "scvae_shape_decoder", "resolution": RES, **preset_kwargs("scvae_shape_decoder", "tiny")}
    system = ShapeVAE({"encoder": enc, "decoder": dec})
    opt = torch.optim.AdamW(system.parameters(), lr=5e-3, weight_decay=0.0)
    for _ in range(STEPS):
        loss = system.compute_losses(batch, train=True)["loss"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(system.parameters(), 1.0)
        opt.step()

    system.eval()
    with torch.no_grad():
        metrics = system.validation_metrics(batch)
        (rec,) = system.reconstruct(batch)
    assert float(metrics["flag_acc"]) >= 0.99, metrics
    assert rec["faces"].shape[0] > 0
    recon = hausdorff_distance(rec["vertices"].numpy(), rec["faces"].numpy(), v, f, samples=20000).mean * RES
    print(f"flag accuracy {float(metrics['flag_acc']):.4f}; mean surface distance: reconstruction {recon:.3f} "
          f"voxel, O-Voxel round trip {round_trip:.3f} voxel")
    assert recon <= round_trip + 1.0, (recon, round_trip, metrics)
