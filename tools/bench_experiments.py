"""Wall-clock time of ``debug=fast`` (2 CPU steps, one validation batch, a checkpoint) per experiment.

Each experiment runs in this process after a warm-up of the imports; the first run of an SC-VAE
experiment also makes its synthetic 32³ data (kept under ``--data-dir`` for the next ones).

    python tools/bench_experiments.py --threads 1 [--experiments quickstart toy] [--budget 60]

With ``--budget S`` the exit status is 1 when an experiment took longer than S seconds.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from trellis2.cli import run_main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--experiments", nargs="*", default=None, help="default: every conf/experiment/*.yaml")
    parser.add_argument("--data-dir", default=None, help="where the synthetic data is made (default: a temp dir)")
    parser.add_argument("--budget", type=float, default=None, help="seconds an experiment may take")
    args = parser.parse_args(argv)

    import torch  # after the arguments: --help answers without loading torch and the library

    from trellis2.train.config import CONFIG_DIR, compose_config
    from trellis2.train.run import train

    torch.set_num_threads(args.threads)
    names = args.experiments or sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))
    rows, over = [], []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("TRELLIS2_DATA_DIR", args.data_dir or str(Path(tmp) / "data"))
        for name in names:
            start = time.perf_counter()
            summary = train(compose_config([f"+experiment={name}", "debug=fast"], output_dir=Path(tmp) / name))
            elapsed = time.perf_counter() - start
            rows.append((name, summary["status"], elapsed))
            if args.budget is not None and elapsed > args.budget:
                over.append(name)
    print(f"{'experiment':<28} {'status':<10} {'seconds':>8}   (debug=fast, {args.threads} thread(s))")
    for name, status, elapsed in rows:
        print(f"{name:<28} {status:<10} {elapsed:8.1f}")
    if over:
        print(f"over the {args.budget:.0f} s budget: {', '.join(over)}")
        return 1
    return 0


if __name__ == "__main__":
    run_main(main)
