"""``python -m trellis2.train +experiment=NAME [overrides...]`` (and the ``trellis2-train`` script).

Exit status: 0 finished; 2 bad configuration; ``128 + signal`` when preempted (SIGTERM/SIGUSR1); 130 when
interrupted (Ctrl-C) before training starts (during the fit Lightning handles it); 1 any other failure.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Optional, Sequence

__all__ = ["EXIT_INTERRUPTED", "main"]

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for a command stopped by Ctrl-C


def _exit_at_once(signum, frame) -> None:
    """Ctrl-C while Hydra and the training stack load. Exits at once: a KeyboardInterrupt raised inside a
    half-done import leaves broken modules behind, and the next import would fail with a misleading error."""
    print("trellis2.train: interrupted", file=sys.stderr, flush=True)
    os._exit(EXIT_INTERRUPTED)


def main(argv: Optional[Sequence[str]] = None) -> None:
    signal.signal(signal.SIGINT, _exit_at_once)  # until trellis2.train.cli has loaded the training stack
    # imported after the handler is set, not at the top: Ctrl-C while Hydra loads exits 130 too
    from trellis2.train.cli import run_command_line

    try:
        run_command_line(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:
        print("trellis2.train: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
