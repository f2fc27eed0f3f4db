"""Command line: ``dem-jax SUBCOMMAND ...`` (run, render, bench, creep-demo, fit)."""

from __future__ import annotations

import argparse
import sys
import warnings

from dem_jax_cli import commands
from dem_jax_cli import fit as fit_command
from dem_jax_cli.interrupts import finish, interrupts


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dem-jax", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    commands.add_run(sub)
    commands.add_render(sub)
    commands.add_bench(sub)
    commands.add_creep_demo(sub)
    fit_command.add_parser(sub)
    return ap


def user_errors() -> tuple[type[BaseException], ...]:
    """The exception types that mean bad input (a config value, a curve file, a fit that cannot
    be done, a neighbour buffer the user fixed too small), not a bug: the CLI prints their
    message in one line, exit status 2. Every other exception keeps its traceback."""
    from dem_jax.config import ConfigError  # dem_jax.capacity.CapacityError is one
    from fitting.bulk import FitError
    from fitting.data import CurveError

    return (ConfigError, CurveError, FitError)


def _note_warning(command: str):
    """``warnings.showwarning`` for the CLI: ``dem-jax CMD: warning: MESSAGE``, one line, like
    the CLI's other notes (no category, no source line)."""

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"dem-jax {command}: warning: {message}", file=file or sys.stderr)

    return show


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from dem_jax import cache
    from dem_jax.output import STATE, Interrupted

    cache.enable()

    STATE.update(signal=None, out=None, written=[])
    with interrupts(args.command), warnings.catch_warnings():
        warnings.showwarning = _note_warning(args.command)
        try:
            rc = args.func(args)
            if STATE["signal"] is not None:  # its exception was swallowed (a finalizer)
                raise Interrupted(STATE["signal"])
            return rc
        except Interrupted as e:
            finish(args.command, e.signum)
        except Exception as e:
            if not isinstance(e, user_errors()):
                raise
            print(f"dem-jax {args.command}: error: {e}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
