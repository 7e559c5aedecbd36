"""The ``startrack`` command line: one module per subcommand in this package.

Each subcommand module defines ``add_parser(subparsers)`` that registers its
options and sets ``func`` to a function ``run(args) -> int`` (the exit code).
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = ["simulate", "centroid", "identify", "calibrate", "evaluate", "camera", "demo"]


class CliError(Exception):
    """A user error: printed as ``startrack: error: ...`` with exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    from startrack import __version__
    p = argparse.ArgumentParser(prog="startrack", description="Star tracker simulator and calibration tool.")
    p.add_argument("--version", action="version", version=f"startrack {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"startrack.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"startrack.cli.{name}":
                continue  # subcommand not built yet
            raise
        mod.add_parser(sub)
    return p


def add_viz_options(p: argparse.ArgumentParser) -> None:
    """The ``--rerun`` / ``--rrd FILE`` options every command shares."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rerun", action="store_true", help="stream to a live rerun viewer")
    g.add_argument("--rrd", metavar="FILE.rrd", help="save a rerun recording to FILE.rrd")


def viz_from_args(args, name: str):
    """The rerun recording that ``--rrd`` / ``--rerun`` ask for; a viewer that cannot start is a usage error."""
    from startrack.app import viz
    try:
        return viz.from_args(args, name)
    except RuntimeError as exc:
        raise CliError(str(exc)) from exc


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"startrack {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:
        print(f"startrack {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
