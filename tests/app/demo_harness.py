"""Helpers of the demo tests: the demo started in a subprocess on a free loopback port (``demo_process``,
bounded waits, stopped with SIGTERM) and a generated RGBA image."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from PIL import Image

REPO_ROOT = Path(__file__).resolve().parents[2]
HOST = "127.0.0.1"
FAST_STEPS = 2  # sampling steps of the tiny demo pipeline
START_TIMEOUT_S = 240.0  # bounded wait for the server (the machine may be loaded); the start time is reported


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


@dataclass
class DemoProcess:
    proc: subprocess.Popen
    url: str
    sessions_dir: Path
    log: Path
    start_s: float

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


def _wait_ready(proc: subprocess.Popen, url: str, log: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the demo exited with status {proc.returncode}:\n{log.read_text(errors='replace')}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
            pass
        time.sleep(0.1)
    raise TimeoutError(f"the demo did not answer at {url} within {timeout:.0f} s:\n{log.read_text(errors='replace')}")


@contextlib.contextmanager
def demo_process(pipeline_dir: Path, work: Path, *extra: str, env: dict | None = None) -> Iterator[DemoProcess]:
    """``python -m trellis2.app`` on a free 127.0.0.1 port (``env``: more environment variables); stopped with
    SIGTERM (then killed) at exit."""
    port = free_port()
    url = f"http://{HOST}:{port}/"
    sessions_dir = work / "sessions"
    log = work / "demo.log"
    env = dict(os.environ, GRADIO_ANALYTICS_ENABLED="False", HF_HUB_OFFLINE="1", NO_PROXY="127.0.0.1,localhost",
               PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
               **(env or {}))
    cmd = [sys.executable, "-m", "trellis2.app", "--pipeline", str(pipeline_dir), "--host", HOST, "--port",
           str(port), "--threads", "1", "--sessions-dir", str(sessions_dir), *extra]
    with open(log, "wb") as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=str(work))
    try:
        _wait_ready(proc, url, log, START_TIMEOUT_S)
        yield DemoProcess(proc, url, sessions_dir, log, time.perf_counter() - t0)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=30)


def disc_rgba(size: int = 96) -> Image.Image:
    """A coloured disc on a transparent background."""
    yy, xx = np.mgrid[:size, :size]
    alpha = (np.hypot(xx - size * 0.55, yy - size * 0.45) < size * 0.3).astype(np.uint8) * 255
    rgb = np.stack([xx * 255 // size, yy * 255 // size, np.full_like(xx, 128)], -1).astype(np.uint8)
    return Image.fromarray(np.concatenate([rgb, alpha[..., None]], -1), "RGBA")
