"""``python -m trellis2.train +experiment=NAME [overrides...]`` (and the ``trellis2-train`` script).

Exit status: 0 finished; 2 bad configuration; ``128 + signal`` when preempted (SIGTERM/SIGUSR1); 130 when
interrupted (Ctrl-C) before training starts (during the fit Lightning handles it); 1 any other failure.
"""

from __future__ import annotations

import sys
from typing import Optional, Sequence

from trellis2.cli import run_main

__all__ = ["main"]


def main(argv: Optional[Sequence[str]] = None) -> None:
    def command() -> None:
        # imported after run_main set its Ctrl-C handler, not at the top: Ctrl-C while Hydra loads exits 130 too
        from trellis2.train.cli import run_command_line

        run_command_line(sys.argv[1:] if argv is None else argv)

    run_main(command, "trellis2.train")


if __name__ == "__main__":
    main()
