import importlib.util
import shutil
from pathlib import Path

from PIL import Image

from trellis2.data.shards import list_shards


def _tool(repo_root):
    spec = importlib.util.spec_from_file_location("inspect_shards", repo_root / "tools" / "inspect_shards.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_report_sheet_and_verify(synthetic_shards, repo_root, tmp_path, capsys):
    tool = _tool(repo_root)
    sheet = tmp_path / "sheet.png"
    assert tool.main([str(synthetic_shards), "--sheet", str(sheet), "--tile", "16", "--verify"]) == 0
    out = capsys.readouterr().out
    assert "10 samples" in out and "voxels at 64^3" in out and "verified 10 samples: 0 broken" in out
    img = Image.open(sheet)
    assert img.size == (5 * 16, 4 * 16)  # 20 views (10 samples x 2) in a 5-column grid

    broken = tmp_path / "broken"
    shutil.copytree(synthetic_shards, broken)
    shard = list_shards(broken, "val")[0]
    data = bytearray(shard.read_bytes())
    i = data.find(b"OVXL")  # first O-Voxel member: flip a payload byte
    data[i + 200] ^= 0xFF
    shard.write_bytes(bytes(data))
    assert tool.main([str(broken), "--verify"]) == 1
    assert "1 broken" in capsys.readouterr().out


def test_histogram_bins_cover_all_values(repo_root):
    tool = _tool(repo_root)
    lines = tool.histogram([3, 5, 900, 1000, 70000], bins=10)
    assert sum(int(l.split(")")[1].split()[0]) for l in lines) == 5


def test_sheet_tiles_are_labelled_with_the_asset_name(synthetic_shards, repo_root, tmp_path):
    import numpy as np

    from trellis2.data.shards import read_manifest

    tool = _tool(repo_root)
    sheet = tmp_path / "sheet.png"
    labels = tool.contact_sheet(synthetic_shards, ["train"], sheet, max_views=4, tile=96)
    names = {Path(r["source"]).stem for r in read_manifest(synthetic_shards) if r["split"] == "train"}
    assert len(labels) == 4 and set(labels) <= names and labels[0] == labels[1]   # 2 views per sample
    img = np.asarray(Image.open(sheet).convert("RGB")).astype(int)
    strip = img[96 - 12: 96, 0: 96]                  # bottom of the first tile: dark strip with light text
    assert (strip.sum(axis=2) < 150).mean() > 0.5 and (strip.min(axis=2) > 200).any()
    plain = tool.label_tile(Image.new("RGB", (96, 96), (255, 255, 255)), "")
    text = tool.label_tile(Image.new("RGB", (96, 96), (255, 255, 255)), labels[0])
    assert not np.array_equal(np.asarray(plain), np.asarray(text))          # the name is drawn
