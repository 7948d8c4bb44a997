"""Render a mesh, GLB or O-Voxel file to PNGs: shaded (PBR, RGBA), normal and depth views.

    python tools/render_views.py asset.glb --out renders/ --views eval --resolution 512
    python tools/render_views.py bunny.ply --views sphere:8 --kinds shaded normal
    python tools/render_views.py asset_256.ovx --views eval

Views: ``eval`` (the 4 evaluation cameras: radius 10, pitch 30°, FoV 6°), ``sphere:N`` (N Hammersley
directions, FoV 40°, radius (√3/2)/sin(fov/2)) or ``front`` (one view from −y, pitch 10°).
Writes ``<stem>_<kind>_<i>.png`` per view and ``<stem>_<kind>.png``, all views side by side.
Normals are camera-space, viewer-facing, shown as ``(n + 1) / 2``; depth is shown near = white,
far = dark over the covered range.

Meshes and GLBs are loaded with their glTF materials by ``trellis2.render.load_textured_mesh`` (which
reads them through ``trellis2.ovoxel.load_asset``, the loader O-Voxels are made with): normalised to the
unit cube, in the Z-up world frame (glTF Y-up turned to Z-up; ``--up`` overrides the file's up axis).
O-Voxel files (.ovx) are in that frame already; they are read through ``trellis2.ovoxel`` (``read_ovoxel``
+ ``ovoxel_to_mesh``) and shaded with their per-voxel PBR attributes (trilinear, as the official
``MeshWithVoxel``) when present. So a file and its O-Voxel render in the same orientation.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from trellis2.cli import run_main

if TYPE_CHECKING:  # annotations only
    import torch

# torch and the renderer are imported inside the functions that use them, which run after the arguments are
# read: --help answers without loading them

KINDS = ("shaded", "normal", "depth")


def make_cameras(spec: str, resolution: int):
    from trellis2.render import eval_cameras, sphere_cameras

    if spec == "eval":
        return eval_cameras(resolution)
    if spec == "front":
        return eval_cameras(resolution, yaws_deg=(180.0,), pitch_deg=10.0)
    if spec.startswith("sphere:"):
        n = int(spec.split(":", 1)[1])
        if n <= 0:
            raise SystemExit(f"--views sphere:N needs N > 0, got {n}")
        return sphere_cameras(n, fov_deg=40.0, resolution=resolution)
    raise SystemExit(f"unknown --views {spec!r}; use eval, front or sphere:N")


def _ovoxel_asset(path: Path):
    """(vertices, faces, (attribute names, sizes, field) or None) of an O-Voxel file, via trellis2.ovoxel."""
    import torch

    from trellis2.ovoxel import ovoxel_to_mesh
    from trellis2.ovoxel.storage import read_ovoxel
    from trellis2.render import VoxelAttributes

    ov = read_ovoxel(path)
    vertices, faces = ovoxel_to_mesh(ov)
    vertices = vertices.detach().to(torch.float32)
    faces = faces.to(torch.int64)
    field = None
    names = [n for n in ("base_color", "metallic", "roughness", "alpha") if n in ov.attrs]
    if names:
        feats = []
        for n in names:
            a = ov.attrs[n].to(torch.float32)
            a = a / 255.0 if ov.attrs[n].dtype == torch.uint8 else a
            feats.append(a.reshape(a.shape[0], -1))
        voxels = VoxelAttributes(ov.coords, torch.cat(feats, 1), ov.resolution,
                                 origin=ov.aabb[0], voxel_size=ov.voxel_size)
        field = (names, [f.shape[1] for f in feats], voxels)
    return vertices, faces, field


def render_asset(path: Path, cameras, kinds, *, seed: int = 0, background=None, up: str = "auto") -> dict[str, torch.Tensor]:
    """Images (B, C, H, W) in [0, 1] by kind for one asset. ``up`` is a mesh file's up axis (``auto``: y for
    glTF, z otherwise); O-Voxel files are in the Z-up world frame and take only ``auto``."""
    import torch

    from trellis2.ovoxel.asset import SUPPORTED_SUFFIXES
    from trellis2.render import load_textured_mesh, render_mesh, render_textured, sample_point_lights, shade

    lights = sample_point_lights(cameras, torch.Generator().manual_seed(seed))
    out = {}
    if path.suffix.lower() in SUPPORTED_SUFFIXES:
        mesh = load_textured_mesh(path, z_up={"auto": None, "y": True, "z": False}[up])
        vertices, faces = mesh.vertices, mesh.faces
        if "shaded" in kinds:
            out["shaded"] = render_textured(mesh, cameras, lights=lights, background=background)["rgba"]
    else:
        if up != "auto":
            raise SystemExit(f"{path}: --up applies to mesh files; O-Voxel files are in the Z-up world frame")
        vertices, faces, field = _ovoxel_asset(path)
        if "shaded" in kinds:
            attrs = {"position": vertices}
            if field is not None:
                attrs["pbr"] = field[2]
            maps = render_mesh(vertices, faces, cameras, attrs=attrs, normal_space="world")
            b, _, h, w = maps["mask"].shape
            pbr = {"base_color": torch.full((b, 3, h, w), 0.8), "metallic": torch.zeros(b, 1, h, w),
                   "roughness": torch.full((b, 1, h, w), 0.5), "alpha": None}
            if field is not None:
                for name, part in zip(field[0], torch.split(maps["pbr"], field[1], dim=1)):
                    pbr[name] = part
            rgba = shade(pbr["base_color"], pbr["metallic"], pbr["roughness"], maps["normal"], maps["position"],
                         cameras, lights, mask=maps["mask"], alpha=pbr["alpha"])
            if background is not None:
                from trellis2.render import composite_over

                rgba = composite_over(rgba, background)
            out["shaded"] = rgba
    if "normal" in kinds or "depth" in kinds:
        maps = render_mesh(vertices, faces, cameras)
        mask = maps["mask"]
        if "normal" in kinds:
            out["normal"] = torch.cat([(maps["normal"] + 1) / 2 * (mask > 0), mask], 1)
        if "depth" in kinds:
            d = maps["depth"]
            cov = mask > 0.999
            shown = torch.zeros_like(d)
            for i in range(d.shape[0]):
                if cov[i].any():
                    lo, hi = d[i][cov[i]].min(), d[i][cov[i]].max()
                    shown[i] = (1 - 0.8 * (d[i] - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1) * (mask[i] > 0)
            out["depth"] = torch.cat([shown.expand(-1, 3, -1, -1), mask], 1)
    return out


def save_png(img: torch.Tensor, path: Path) -> None:
    from PIL import Image

    arr = (img.detach().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)
    Image.fromarray(arr, "RGBA" if arr.shape[2] == 4 else "RGB").save(path)


def main(argv=None) -> list[Path]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input", type=Path, help="mesh (.glb .gltf .obj .ply .stl .off) or O-Voxel file")
    ap.add_argument("--out", type=Path, default=Path("renders"))
    ap.add_argument("--views", default="eval", help="eval | front | sphere:N")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--seed", type=int, default=0, help="seed of the random point lights")
    ap.add_argument("--background", type=float, nargs=3, default=None, metavar=("R", "G", "B"),
                    help="composite shaded views onto this sRGB colour (default: transparent)")
    ap.add_argument("--up", choices=("auto", "y", "z"), default="auto",
                    help="a mesh file's up axis, y being turned to the Z-up world (auto: y for glTF, "
                         "z otherwise); O-Voxel files are Z-up")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if not args.input.is_file():
        raise SystemExit(f"input not found: {args.input}")
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    cameras = make_cameras(args.views, args.resolution)
    images = render_asset(args.input, cameras, args.kinds, seed=args.seed, background=args.background, up=args.up)
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    stem = args.input.stem.replace(" ", "_")
    for kind, img in images.items():
        for i in range(img.shape[0]):
            p = args.out / f"{stem}_{kind}_{i:02d}.png"
            save_png(img[i], p)
            written.append(p)
        cols = min(img.shape[0], 4)
        rows = math.ceil(img.shape[0] / cols)
        c, h, w = img.shape[1:]
        sheet = torch.zeros(c, rows * h, cols * w)
        for i in range(img.shape[0]):
            r, k = divmod(i, cols)
            sheet[:, r * h:(r + 1) * h, k * w:(k + 1) * w] = img[i]
        p = args.out / f"{stem}_{kind}.png"
        save_png(sheet, p)
        written.append(p)
    for p in written:
        print(p)
    return written


def _command() -> int:
    main()
    return 0


if __name__ == "__main__":
    run_main(_command)
