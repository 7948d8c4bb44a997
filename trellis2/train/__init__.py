"""``python -m trellis2.train +experiment=NAME [overrides...]``: the training entry point (also ``trellis2-train``).

Composes the Hydra config (``conf/``, shipped inside the package as ``trellis2/conf``; the debug presets are part
of the composition, so the command line wins over them and ``--cfg job`` shows what runs), checks the whole
configuration before any work, builds the parts from the registries, trains, and prints one summary line.

| module | what |
|---|---|
| :mod:`~trellis2.train.config` | composing the config (:func:`compose_config`), its resolvers, :class:`ConfigError` |
| :mod:`~trellis2.train.checks` | the start-up check of the command line, before torch loads |
| :mod:`~trellis2.train.build` | the checks that need the registries; data module, system, callbacks, loggers, trainer |
| :mod:`~trellis2.train.fsdp` | FSDP units, Lightning's FSDP strategy on CPU processes, a full checkpoint's optimizer state |
| :mod:`~trellis2.train.launch_env` | what the process launcher tells a process through its environment |
| :mod:`~trellis2.train.run` | run directory, resume, the fit, the summary (:func:`train`, :func:`run`) |
| :mod:`~trellis2.train.cli` | the command line: the start-up check, then Hydra's main with the run |
| :mod:`~trellis2.train.__main__` | ``python -m trellis2.train``: Ctrl-C while it starts exits 130 |

Kept light on purpose (nothing is imported here): ``python -m trellis2.train`` rejects a bad command line
before torch and Lightning load. Import from the submodules, e.g. ``from trellis2.train.run import train``.
"""
