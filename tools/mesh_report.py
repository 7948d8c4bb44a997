"""Quality report of meshes: components, holes, non-manifold edges and vertices, watertightness,
self-intersections, inner shells, duplicate and degenerate faces.

    python tools/mesh_report.py FILE [FILE ...] [--json OUT.json]

Prints one Markdown table row per file (``~`` before a self-intersection count estimated from a sample of the
candidate face pairs); an unreadable file is one line on stderr and the others still run (exit status 2 then).
See :mod:`trellis2.ovoxel.quality`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from trellis2.cli import run_main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument("--json", type=Path, help="also write the reports here")
    parser.add_argument("--max-pair-checks", type=int, default=2_000_000,
                        help="face pairs tested for self-intersection at most (a sample past it)")
    args = parser.parse_args(argv)
    from trellis2.ovoxel.errors import AssetLoadError
    from trellis2.ovoxel.quality import file_quality, quality_table

    reports, failed = [], 0
    for path in args.files:
        try:
            reports.append(file_quality(path, max_pair_checks=args.max_pair_checks))
        except (AssetLoadError, OSError, ValueError) as exc:
            print(f"mesh_report: {exc}", file=sys.stderr)
            failed += 1
    if reports:
        print(quality_table(reports))
    if args.json:
        args.json.write_text(json.dumps(reports, indent=2) + "\n")
    return 2 if failed else 0


if __name__ == "__main__":
    run_main(main)
