"""``python -m trellis2.generate``: Hydra reads the command line into ``conf/generate.yaml`` and
:func:`trellis2.generate.runner.run` generates (see :mod:`trellis2.generate`)."""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

import trellis2.generate
from trellis2.generate import CONFIG_DIR
from trellis2.generate.options import EXIT_CONFIG_ERROR, OptionError, check_command_line
from trellis2.cli import run_main


def help_text() -> str:
    """The command's description and its settings, as ``conf/generate.yaml`` documents them (Hydra's own
    ``--help`` would list every config group of the shared tree, training's included, in seconds)."""
    settings = (CONFIG_DIR / "generate.yaml").read_text().split("\nhydra:", 1)[0].rstrip()
    return (f"{trellis2.generate.__doc__.strip()}\n\nSettings (key=value on the command line; defaults from "
            f"conf/generate.yaml):\n\n{settings}\n")


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="generate")
def _hydra_main(cfg: DictConfig) -> None:
    from trellis2.generate.runner import run  # here: --cfg and config errors answer without loading torch

    code = run(cfg)
    if code:
        sys.exit(code)


def main() -> int:
    if any(arg in ("-h", "--help", "--hydra-help") for arg in sys.argv[1:]):
        print(help_text())
        return 0
    try:
        check_command_line(sys.argv[1:], CONFIG_DIR / "generate.yaml")
    except OptionError as exc:
        print(f"trellis2.generate: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    _hydra_main()
    return 0


if __name__ == "__main__":
    run_main(main, "trellis2.generate")
