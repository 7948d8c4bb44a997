#!/usr/bin/env python
"""Convert meshes to O-Voxel files and back, printing the time of each step.

Examples::

    python tools/convert.py to-ovoxel bunny.ply bunny_256.ovx --resolution 256 --material
    python tools/convert.py to-mesh bunny_256.ovx bunny_256.ply --oriented
    python tools/convert.py to-glb bunny_256.ovx bunny_256.glb --texture-size 1024 --simplify-to 50000
    python tools/convert.py info bunny_256.ovx

``to-ovoxel`` applies the checks of ``python -m trellis2.data.prepare`` (``trellis2.data.checks``):
a missing texture, buffer or material texture, a truncated or empty file, a mesh without faces and a
conversion without voxels are refused with one line naming the file and the reason (status 2), and no
output is written.

Frame: O-Voxels are in the Z-up world frame. ``to-ovoxel`` loads with ``trellis2.ovoxel.load_asset``,
which turns glTF's Y-up into Z-up (``--up`` overrides the file's up axis); ``to-glb`` writes glTF Y-up
(``--keep-axes`` writes the O-Voxel's axes unchanged), so a GLB export re-loads onto its O-Voxel.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from trellis2.data.checks import inspect_asset_file, check_voxel_count
from trellis2.ovoxel.errors import OVoxelError
from trellis2.cli import run_main


UP_TO_Z_UP = {"auto": None, "y": True, "z": False}   # --up → load_asset(z_up=...)


def _timed(label: str, fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    print(f"{label:<28s} {time.perf_counter() - t0:8.3f} s")
    return out


def cmd_to_ovoxel(args: argparse.Namespace) -> None:
    from trellis2.ovoxel import mesh_to_ovoxel
    from trellis2.ovoxel.asset import load_asset
    from trellis2.ovoxel.convert import check_mesh_arrays
    from trellis2.ovoxel.material import voxelize_material
    from trellis2.ovoxel.storage import write_ovoxel

    name = Path(args.input).name
    for warning in inspect_asset_file(args.input):
        print(f"  warning: {name}: {warning}")
    asset = _timed("load + normalise", load_asset, args.input, z_up=UP_TO_Z_UP[args.up])
    check_mesh_arrays(asset.vertices, asset.faces, name=name)
    frame = "Y-up file turned Z-up" if asset.converted_from_y_up else "file axes kept"
    print(f"  {asset.vertices.shape[0]} vertices, {asset.num_faces} faces, {len(asset.materials)} material(s), "
          f"{frame}")
    timings: dict = {}
    ov = _timed(f"mesh -> O-Voxel @{args.resolution}", mesh_to_ovoxel, asset.vertices, asset.faces,
                args.resolution, boundary_weight=args.boundary_weight,
                regularization_weight=args.regularization_weight, timings=timings)
    print("  " + ", ".join(f"{k} {v:.3f}" for k, v in timings.items()))
    print(f"  {ov.num_voxels} voxels, {int(ov.flags.sum())} flags")
    check_voxel_count(ov.num_voxels, args.resolution, name=name)
    if args.material:
        ov.attrs.update(_timed("voxelize material", voxelize_material, asset, ov))
    n = _timed("write", write_ovoxel, ov, args.output, dual_vertex_dtype=args.dv_dtype)
    print(f"  {n} bytes ({n / max(ov.num_voxels, 1):.2f} B/voxel) -> {args.output}")


def cmd_to_mesh(args: argparse.Namespace) -> None:
    import trimesh

    from trellis2.ovoxel import ovoxel_to_mesh
    from trellis2.ovoxel.storage import read_ovoxel

    ov = _timed("read", read_ovoxel, args.input)
    v, f = _timed("O-Voxel -> mesh", ovoxel_to_mesh, ov, oriented=args.oriented)
    mesh = trimesh.Trimesh(v.numpy(), f.numpy(), process=False)
    if ov.attrs.get("base_color") is not None:
        from trellis2.ovoxel.material import sample_attrs

        col = sample_attrs(ov, v, ["base_color"])["base_color"].numpy()
        mesh.visual.vertex_colors = (col * 255).clip(0, 255).astype("uint8")
    _timed("export", mesh.export, args.output)
    print(f"  {v.shape[0]} vertices, {f.shape[0]} faces -> {args.output}")


def cmd_to_glb(args: argparse.Namespace) -> None:
    from trellis2.ovoxel.export import ovoxel_to_glb
    from trellis2.ovoxel.quality import quality_table
    from trellis2.ovoxel.storage import read_ovoxel

    ov = _timed("read", read_ovoxel, args.input)
    info = _timed("O-Voxel -> GLB", ovoxel_to_glb, ov, args.output, texture_size=args.texture_size,
                  simplify_to=args.simplify_to or None, z_up=not args.keep_axes)
    quality, post = info.pop("mesh_quality"), info.pop("postprocess")
    print("  " + ", ".join(f"{k} {v:.3f}" for k, v in info.pop("timings_s").items()))
    print(f"  clean-up: {post['faces_in']} -> {post['faces_out']} faces, {post['holes_filled']} holes filled, "
          f"removed {post['removed']}; " + ", ".join(f"{k} {v:.3f} s" for k, v in post["timings_s"].items()))
    print(f"  {json.dumps(info)} -> {args.output}")
    print(quality_table([{"name": Path(args.output).name, **quality}]))


def cmd_info(args: argparse.Namespace) -> None:
    from trellis2.ovoxel.storage import read_header

    header = read_header(args.input)
    header.pop("sections", None)
    print(json.dumps(header, indent=2))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("to-ovoxel", help="mesh file -> O-Voxel file")
    a.add_argument("input")
    a.add_argument("output")
    a.add_argument("--resolution", "-r", type=int, default=256)
    a.add_argument("--boundary-weight", type=float, default=0.2)
    a.add_argument("--regularization-weight", type=float, default=1e-2)
    a.add_argument("--material", action="store_true", help="also voxelise the PBR material")
    a.add_argument("--dv-dtype", default="uint8", choices=["uint8", "float16", "float32"])
    a.add_argument("--up", choices=tuple(UP_TO_Z_UP), default="auto",
                   help="the file's up axis, y being turned to the Z-up world (auto: y for glTF, z otherwise)")
    a.set_defaults(fn=cmd_to_ovoxel)
    b = sub.add_parser("to-mesh", help="O-Voxel file -> mesh file (ply/obj/stl/glb, vertex colours if any)")
    b.add_argument("input")
    b.add_argument("output")
    b.add_argument("--oriented", action="store_true", help="consistently oriented (outward) faces")
    b.set_defaults(fn=cmd_to_mesh)
    c = sub.add_parser("to-glb", help="O-Voxel file -> textured PBR GLB")
    c.add_argument("input")
    c.add_argument("output")
    c.add_argument("--texture-size", type=int, default=1024)
    c.add_argument("--simplify-to", type=int, default=50_000, help="target faces (0: no simplification)")
    c.add_argument("--keep-axes", action="store_true",
                   help="write the O-Voxel's axes unchanged instead of turning the Z-up world into glTF Y-up")
    c.set_defaults(fn=cmd_to_glb)
    d = sub.add_parser("info", help="print the header of an O-Voxel file")
    d.add_argument("input")
    d.set_defaults(fn=cmd_info)
    args = p.parse_args(argv)
    try:
        args.fn(args)
    except (OVoxelError, OSError) as exc:   # bad input: one line, no traceback
        print(f"convert {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    run_main(main)
