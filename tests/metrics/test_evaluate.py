"""trellis2.metrics.evaluate: the reconstruction evaluation loop on tiny meshes (the O-Voxel round trip,
a given reconstruction, references that cannot be read or scored)."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from trellis2.metrics.evaluate import (EvalSettings, Reconstruction, ReferenceMesh, evaluate_reconstructions,
                                       ovoxel_round_trip)

FAST = EvalSettings(md_points=5000, cd_points=5000, cd_views=20, cd_view_resolution=32, image_size=64)


def _reference(name: str, mesh: trimesh.Trimesh) -> ReferenceMesh:
    return ReferenceMesh(name, np.asarray(mesh.vertices, np.float64) * 0.9, np.asarray(mesh.faces, np.int64))


def test_round_trip_rows_and_failures():
    refs = [
        _reference("ball", trimesh.creation.icosphere(subdivisions=3, radius=0.5)),
        _reference("box", trimesh.creation.box()),
        ReferenceMesh("empty", None, None, error=ValueError("empty file")),                     # unreadable
        ReferenceMesh("line", np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]]), np.array([[0, 1, 2]])),  # no voxels
    ]
    result = evaluate_reconstructions(refs, 32, FAST, progress=False)
    rows = {r["asset"]: r for r in result.rows}
    assert list(rows) == ["ball", "box", "line"] and result.seconds > 0
    assert result.failed == [{"asset": "empty", "error": "ValueError: empty file"}]
    for name in ("ball", "box"):
        r = rows[name]
        assert r["tokens"] > 0 and r["decode_s"] > 0 and r["eval_s"] > 0 and r["faces"] == len(refs[0 if name == "ball" else 1].faces)
        # one voxel at 32³ is 1/32 of the unit cube: an O-Voxel round trip stays well inside it
        assert r["md"] < (1 / 32) ** 2 * 1e6 and 0 < r["md_f1"] <= 1 and 0 < r["cd_f1"] <= 1
        assert 0 < r["normal_psnr"] <= 100 and "normal_lpips" not in r
    # scored, as an empty reconstruction: no distance, zero F1
    assert rows["line"]["tokens"] == 0 and math.isnan(rows["line"]["md"]) and rows["line"]["cd_f1"] == 0.0


def test_given_reconstruction_and_its_failures():
    ball = _reference("ball", trimesh.creation.icosphere(subdivisions=3, radius=0.5))
    box = _reference("box", trimesh.creation.box())

    def reconstruct(ref: ReferenceMesh) -> Reconstruction:
        if ref.name == "box":
            raise RuntimeError("decoder diverged")
        return Reconstruction(ref.vertices, ref.faces, tokens=7, encode_s=0.0, decode_s=0.5)

    result = evaluate_reconstructions([ball, box], 32, FAST, reconstruct=reconstruct,
                                      lpips_fn=lambda a, b: (a - b).abs().mean(dim=(1, 2, 3)), progress=False)
    assert result.failed == [{"asset": "box", "error": "RuntimeError: decoder diverged"}]
    (row,) = result.rows
    # the reference itself: no distance, identical normal maps (PSNR capped at 100 dB, zero LPIPS)
    assert row["tokens"] == 7 and row["decode_s"] == 0.5
    assert row["md"] < 1e-6 and row["md_f1"] == 1.0 and row["normal_psnr"] == 100.0 and row["normal_lpips"] == 0.0


def test_ovoxel_round_trip_counts_voxels():
    ball = _reference("ball", trimesh.creation.icosphere(subdivisions=2, radius=0.5))
    rec = ovoxel_round_trip(ball.vertices, ball.faces, 16)
    assert rec.tokens == rec.ovoxel.num_voxels > 0 and len(rec.faces) > 0 and rec.vertices.dtype == np.float64
