"""tools/eval_recon.py end to end on tiny inputs: a folder of meshes and a data shard."""

from __future__ import annotations

import csv
import importlib.util
import io
import tarfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

REPO = Path(__file__).resolve().parents[2]
FAST = ["--resolution", "32", "--md-points", "5000", "--cd-points", "5000", "--cd-views", "20",
        "--cd-view-resolution", "32", "--image-size", "64", "--lpips", "off"]


def _tool():
    spec = importlib.util.spec_from_file_location("eval_recon", REPO / "tools" / "eval_recon.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _read(out: Path) -> list[dict]:
    with open(out / "per_asset.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_mesh_folder_gives_csv_and_table(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.icosphere(subdivisions=3).export(meshes / "ball.ply")
    trimesh.creation.box().export(meshes / "box.stl")
    out = tmp_path / "out"
    assert _tool().main(["--meshes", str(meshes), "--out", str(out), *FAST]) == 0
    rows = _read(out)
    assert [r["asset"] for r in rows] == ["ball", "box"]
    for r in rows:
        assert int(r["tokens"]) > 0 and float(r["decode_s"]) > 0
        # one voxel at 32³ is 1/32 of the unit cube: an O-Voxel round trip stays well inside it
        assert float(r["md"]) < (1 / 32) ** 2 * 1e6 and 0 < float(r["normal_psnr"]) <= 100
    table = (out / "table.md").read_text()
    assert "MD ×1e6" in table and "F1@1e-6" in table and "PSNR-N" in table and "**mean (2)**" in table


@pytest.mark.slow
def test_data_shards_are_read_through_the_mesh_member(tmp_path):
    from trellis2.data.format import encode_mesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=0.45)
    shard = tmp_path / "val-000000.tar"
    with tarfile.open(shard, "w") as tar:
        data = encode_mesh(np.asarray(m.vertices), np.asarray(m.faces))
        info = tarfile.TarInfo("abc123.mesh.npz")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    out = tmp_path / "out"
    assert _tool().main(["--meshes", str(tmp_path), "--out", str(out), *FAST]) == 0
    rows = _read(out)
    assert [r["asset"] for r in rows] == ["abc123"] and int(rows[0]["faces"]) == len(m.faces)


def _tiny_shape_vae_checkpoint(path: Path, resolution: int = 32) -> None:
    """A randomly initialised tiny SC-VAE written the way trellis2 checkpoints are (hparams + meta)."""
    import lightning
    import torch

    from trellis2.models.presets import preset_kwargs
    from trellis2.systems.scvae import ShapeVAE

    torch.manual_seed(0)
    enc = {"name": "scvae_encoder", **preset_kwargs("scvae_encoder", "tiny")}
    dec = {"name": "scvae_shape_decoder", **preset_kwargs("scvae_shape_decoder", "tiny"), "resolution": resolution}
    system = ShapeVAE({"encoder": enc, "decoder": dec})
    ckpt = {"state_dict": system.state_dict(), "hyper_parameters": dict(system.hparams),
            "pytorch-lightning_version": lightning.__version__}
    system.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)


@pytest.mark.slow
def test_ckpt_evaluates_the_vae_reconstruction(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.icosphere(subdivisions=3, radius=0.45).export(meshes / "ball.ply")
    ckpt = tmp_path / "tiny.ckpt"
    _tiny_shape_vae_checkpoint(ckpt)
    out = tmp_path / "out"
    assert _tool().main(["--meshes", str(meshes), "--ckpt", str(ckpt), "--out", str(out), *FAST]) == 0
    rows = _read(out)
    # latent tokens, not voxels: the SC-VAE downsamples the 32³ O-Voxel
    assert 0 < int(rows[0]["tokens"]) < 200 and float(rows[0]["decode_s"]) > 0
    assert "SC-VAE reconstruction (tiny.ckpt)" in (out / "table.md").read_text()
    with pytest.raises(SystemExit, match="does not match the checkpoint"):
        _tool().main(["--meshes", str(meshes), "--ckpt", str(ckpt), "--out", str(out), *FAST[:0],
                      "--resolution", "64", "--lpips", "off"])


def test_ckpt_that_is_not_a_trellis2_checkpoint_is_refused(tmp_path):
    import torch

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box().export(meshes / "box.stl")
    torch.save({"state_dict": {}}, tmp_path / "x.ckpt")
    with pytest.raises(SystemExit, match="not a trellis2 checkpoint"):
        _tool().main(["--meshes", str(meshes), "--ckpt", str(tmp_path / "x.ckpt"), "--out", str(tmp_path / "o"), *FAST])


def test_missing_input_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default --out is relative to the working directory
    with pytest.raises(SystemExit, match="neither a folder of meshes nor data shards"):
        _tool().main(["--meshes", str(tmp_path / "nope"), *FAST])
    assert not (tmp_path / "eval_recon_R32").exists() and not any(tmp_path.glob("eval_recon_R*"))


@pytest.mark.slow
def test_materials_are_compared_with_the_textured_asset(tmp_path, shared_meshes):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "BoxTextured.glb").write_bytes((shared_meshes / "BoxTextured.glb").read_bytes())
    out = tmp_path / "out"
    fast = [a if a != "32" else "64" for a in FAST]  # 64³ voxels: the texture survives at a readable scale
    assert _tool().main(["--meshes", str(meshes), "--out", str(out), "--materials", *fast]) == 0
    row = _read(out)[0]
    # constant metallic / roughness / alpha factors are reproduced exactly; the texture approximately
    assert float(row["mra_psnr"]) == 100.0
    assert 20 < float(row["base_color_psnr"]) < 100 and 18 < float(row["shaded_psnr"]) < 100
    assert "base colour PSNR" in (out / "table.md").read_text()


def test_bad_assets_are_listed_and_the_rest_scored(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box().export(meshes / "box.stl")
    (meshes / "empty.glb").write_bytes(b"")                                 # unreadable
    (meshes / "cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                      "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")  # no faces
    (meshes / "line.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # loads, but no voxels
    whole = io.BytesIO()
    trimesh.creation.box().export(whole, file_type="glb")
    (meshes / "cut.glb").write_bytes(whole.getvalue()[: len(whole.getvalue()) // 2])  # a truncated download
    out = tmp_path / "out"
    status = _tool().main(["--meshes", str(meshes), "--out", str(out), *FAST])
    assert status == 1                                                       # some assets failed
    rows = {r["asset"]: r for r in _read(out)}
    assert set(rows) == {"box", "cloud", "empty", "line", "cut"}
    assert "truncated" in rows["cut"]["error"] and "JSONDecodeError" not in rows["cut"]["error"], rows["cut"]
    assert float(rows["box"]["md"]) < (1 / 32) ** 2 * 1e6 and not rows["box"]["error"]
    assert "empty file" in rows["empty"]["error"] and "no faces" in rows["cloud"]["error"]
    assert int(rows["line"]["tokens"]) == 0 and not rows["line"]["error"]   # scored: an empty reconstruction
    table = (out / "table.md").read_text()
    assert "**mean (2)**" in table and "Failed (3)" in table
    assert "empty: " in table and "cloud: " in table
