"""The ``dem-jax`` command line: the application layer above the engine (:mod:`dem_jax`) and
the fitting library (:mod:`fitting`).

Everything that belongs to a command line lives here and only here: argument parsing, exit
statuses, the one JSON line on stdout, the one-line errors on stderr, the interrupt handling.
The libraries import nothing from this package (tests/test_layers.py). Subcommands: run,
render, bench, creep-demo (:mod:`dem_jax_cli.commands`), fit (:mod:`dem_jax_cli.fit`);
``main`` in :mod:`dem_jax_cli.main`.
"""

from dem_jax_cli.main import main

__all__ = ["main"]
