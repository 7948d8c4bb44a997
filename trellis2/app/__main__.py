"""``python -m trellis2.app --pipeline DIR [--host 127.0.0.1 --port 7860]``: the web demo.

Reads the pipeline folder (official layout, trellis2's own or a mix, as ``python -m trellis2.generate``)
and its texturing pipeline when it has one (``texturing_pipeline.json`` / ``.yaml``; ``--texturing-pipeline``
names another folder, ``--no-texturing`` skips it) and serves the page on ``host:port`` as soon as the folders
are parsed (the page's defaults come from them); the models load after that, once, and a request that needs
them waits for them (``models loaded`` is printed when they are in). Loopback by default; nothing is fetched
from the internet (gradio's analytics and version check are off and its fonts are served locally). Every
session's files are removed when the server stops (Ctrl-C or SIGTERM), and so are the files gradio keeps
for the page and for ``gradio_client`` calls (uploads, results): gradio's cache is a fresh folder of this
server (inside ``$GRADIO_TEMP_DIR`` when that is set, else in the system's temporary folder).

Exit status: 0 after a clean stop; 2 for a bad pipeline folder, a missing model file or a bad option (the
message names it), before the page is served or, for a failure found while loading, right after.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

from trellis2.cli import run_main

_STARTED = time.perf_counter()  # before the heavy imports of main(), so "ready ... after start" counts them

__all__ = ["main", "parse_args"]

EXIT_CONFIG_ERROR = 2


def parse_args(argv: Optional[list[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m trellis2.app", description=__doc__.splitlines()[0])
    p.add_argument("--pipeline", required=True, help="pipeline folder (pipeline.json + ckpts/, or pipeline.yaml)")
    p.add_argument("--texturing-pipeline", default=None,
                   help="folder of the texturing pipeline (default: --pipeline's, when it has one)")
    p.add_argument("--no-texturing", action="store_true", help="do not load a texturing pipeline")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default: loopback only)")
    p.add_argument("--port", type=int, default=7860)
    p.add_argument("--device", default="auto", help="auto (cuda when available) | cpu | cuda | cuda:N")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--texture-size", type=int, default=None,
                   help="texture size shown at start, one of the page's sizes (default: the pipeline export's)")
    p.add_argument("--decimation-target", type=int, default=None,
                   help="face budget shown at start (default: the pipeline export's)")
    p.add_argument("--sessions-dir", default=None,
                   help="where session folders go (default: a fresh temporary folder, removed at exit)")
    return p.parse_args(argv)


def _stop_on_sigterm(signum, frame):  # gradio's launch loop closes the server on KeyboardInterrupt
    raise KeyboardInterrupt


def _config_error(exc: BaseException) -> int:
    print(f"trellis2.app: {type(exc).__name__}: {exc}", file=sys.stderr)
    return EXIT_CONFIG_ERROR


def _gradio_cache() -> Path:
    """A fresh folder for gradio's file cache (``GRADIO_TEMP_DIR``, read when gradio is imported), inside the
    one the user set, if any: what it holds goes with the server."""
    parent = os.environ.get("GRADIO_TEMP_DIR") or None
    if parent is not None:
        os.makedirs(parent, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix="trellis2-demo-gradio-", dir=parent))


def main(argv: Optional[list[str]] = None) -> int:
    args = parse_args(argv)
    os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
    cache = _gradio_cache()
    previous = os.environ.get("GRADIO_TEMP_DIR")
    os.environ["GRADIO_TEMP_DIR"] = str(cache)
    try:
        return _serve(args)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        if previous is None:
            os.environ.pop("GRADIO_TEMP_DIR", None)
        else:
            os.environ["GRADIO_TEMP_DIR"] = previous


def _serve(args: argparse.Namespace) -> int:
    # after the arguments: --help and a bad option answer without loading torch, the pipelines and gradio
    import torch

    from trellis2.app.adapter import DemoBackend
    from trellis2.app.sessions import SessionDirs
    from trellis2.app.ui import CACHE_CLEANUP, build_demo
    from trellis2.pipelines import PipelineConfigError, read_pipeline_spec, read_texturing_spec
    from trellis2.pipelines.spec import TEXTURING_FILES
    from trellis2.registry import UnknownPluginError

    load_errors = (FileNotFoundError, PipelineConfigError, UnknownPluginError, ImportError, ValueError, KeyError)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    try:
        spec = read_pipeline_spec(args.pipeline)
        folder = Path(args.texturing_pipeline or args.pipeline)
        texturing_spec = None
        if not args.no_texturing and (args.texturing_pipeline or any((folder / f).is_file() for f in TEXTURING_FILES)):
            texturing_spec = read_texturing_spec(folder)
        backend = DemoBackend.from_specs(spec, texturing_spec, device=device, texture_size=args.texture_size,
                                         decimation_target=args.decimation_target)
    except load_errors as exc:
        return _config_error(exc)
    signal.signal(signal.SIGTERM, _stop_on_sigterm)
    with SessionDirs(args.sessions_dir) as sessions:
        demo = build_demo(backend, sessions)
        demo.queue(default_concurrency_limit=1)
        try:
            # the page is served first (its defaults come from the parsed folders); requests that need a
            # model wait while the models load below
            _, url, _ = demo.launch(server_name=args.host, server_port=args.port, share=False, ssr_mode=False,
                                    mcp_server=False, pwa=False, show_error=True, quiet=True,
                                    allowed_paths=[str(sessions.root)], prevent_thread_lock=True)
            what = "image to 3D and texturing" if texturing_spec is not None else "image to 3D (no texturing pipeline)"
            print(f"trellis2.app: serving {args.pipeline}, {what}, at {url} "
                  f"(page ready {time.perf_counter() - _STARTED:.1f} s after start; session files in {sessions.root}, gradio cache cleaned every {CACHE_CLEANUP[0]} s); "
                  f"loading the models", flush=True)
            try:
                backend.load()
            except load_errors as exc:
                return _config_error(exc)
            print(f"trellis2.app: models loaded ({time.perf_counter() - _STARTED:.1f} s after start)", flush=True)
            demo.block_thread()
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM before the launch loop took over
            pass
        finally:
            demo.close()
    return 0


if __name__ == "__main__":
    run_main(main, "trellis2.app")
