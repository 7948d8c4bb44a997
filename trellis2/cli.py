"""What every command line of trellis2 shares: :func:`run_main`, the body of each entry point's
``if __name__ == "__main__":``.

An entry point keeps its module's top-level imports light (the standard library, argument parsing) and
imports the heavy libraries (torch, the models, gradio) after reading its arguments, so ``--help`` and a
bad argument answer at once. Ctrl-C is then handled here, wherever it comes:

* in the middle of an import (start-up, mostly) the process exits at once with status 130: a
  ``KeyboardInterrupt`` raised inside a module that is still loading leaves it half-initialised, and a
  library that swallows the exception (a bare ``except:``) would go on and fail later with a misleading error;
* anywhere else it raises ``KeyboardInterrupt`` as usual (the command's own clean-up runs, and a command that
  handles it, as the web demo's server loop, keeps doing so); one that reaches :func:`run_main` exits 130
  with one line instead of a traceback.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import Callable, NoReturn, Optional

__all__ = ["EXIT_INTERRUPTED", "run_main"]

EXIT_INTERRUPTED = 130  # 128 + SIGINT: what a shell reports for a command stopped by Ctrl-C
_IMPORT_MACHINERY = "<frozen importlib._bootstrap"  # the code of the frames that run an import


def _importing(frame: Optional[FrameType]) -> bool:
    while frame is not None:
        if frame.f_code.co_filename.startswith(_IMPORT_MACHINERY):
            return True
        frame = frame.f_back
    return False


def run_main(main: Callable[[], Optional[int]], name: Optional[str] = None) -> NoReturn:
    """Exit with the status ``main()`` returns (``None`` is 0); Ctrl-C exits with :data:`EXIT_INTERRUPTED`
    and the one line ``NAME: interrupted`` instead of a traceback (see the module docstring). ``name``: the
    command's name (default: the script's, ``sys.argv[0]`` without its suffix)."""
    message = f"{name or Path(sys.argv[0]).stem}: interrupted"

    def interrupted() -> None:
        sys.stdout.flush()
        print(message, file=sys.stderr, flush=True)

    def on_sigint(signum: int, frame: Optional[FrameType]) -> None:
        if _importing(frame):
            interrupted()
            os._exit(EXIT_INTERRUPTED)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_sigint)
    try:
        status = main()
    except KeyboardInterrupt:
        interrupted()
        sys.exit(EXIT_INTERRUPTED)
    sys.exit(status)
