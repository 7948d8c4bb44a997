"""What every command line of trellis2 shares: :func:`run_main`, the body of each entry point's
``if __name__ == "__main__":``.

An entry point keeps its module's top-level imports light (the standard library, argument parsing) and
imports the heavy libraries (torch, the models, gradio) after reading its arguments, so ``--help`` and a
bad argument answer at once and a Ctrl-C during those imports is caught here like one at any later point.
"""

from __future__ import annotations

import sys
from typing import Callable, NoReturn, Optional

__all__ = ["EXIT_INTERRUPTED", "run_main"]

EXIT_INTERRUPTED = 130  # 128 + SIGINT: what a shell reports for a command stopped by Ctrl-C


def run_main(main: Callable[[], Optional[int]]) -> NoReturn:
    """Exit with the status ``main()`` returns (``None`` is 0); Ctrl-C (SIGINT) exits with
    :data:`EXIT_INTERRUPTED` and one line instead of a traceback."""
    try:
        status = main()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    sys.exit(status)
