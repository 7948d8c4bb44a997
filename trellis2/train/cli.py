"""The command line of ``python -m trellis2.train``: the start-up check of the overrides, then Hydra's main with
the training run.

The training stack (torch, Lightning, the plugins) is imported only once Hydra runs the job: ``--help``,
``--cfg job`` and a command line that does not compose need Hydra and OmegaConf alone.
"""

from __future__ import annotations

import signal
import sys
from typing import Sequence

import hydra
from omegaconf import DictConfig

from trellis2.train.checks import exit_on_config_error
from trellis2.train.config import CONFIG_DIR, CONFIG_NAME

__all__ = ["hydra_main", "run_command_line"]


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name=CONFIG_NAME)
def hydra_main(cfg: DictConfig) -> None:
    # imported here, not at the top: --help, --cfg and config errors need no torch or Lightning (start-up time)
    from trellis2.train.run import run

    # the training stack has loaded: from here Ctrl-C raises KeyboardInterrupt (Lightning's fit shuts down on it)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    code = run(cfg)
    if code:
        sys.exit(code)


def run_command_line(argv: Sequence[str]) -> None:
    """Exit with status 2 when the overrides do not compose (before the training stack loads), else hand them
    to Hydra."""
    sys.argv[1:] = exit_on_config_error(argv)
    hydra_main()
