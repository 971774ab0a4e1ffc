"""Subcommands of the ``gearcap`` command line.

Each module here defines ``register(subparsers)``, which adds its subparser and sets ``func`` (called
with the parsed arguments, returning the exit code). `gearcap.cli` discovers the modules, so adding a
command is adding a module with one function; ``ORDER`` (optional) sorts the help listing.
Raise `GearcapError` for bad input: the CLI prints it as one line and exits with code 2.
"""

from __future__ import annotations

import argparse


def debug_parent() -> argparse.ArgumentParser:
    """A parent parser so that ``--debug`` also works after the subcommand."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    return p
