"""The `gearcap` command line (also `python -m gearcap`).

Subcommands live in `gearcap.commands`, one module each with a ``register(subparsers)`` function;
they are discovered here. Bad input (`GearcapError`, including config errors) ends with a one-line
message on stderr and exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from . import __version__
from ._core import GearcapError


def _command_modules():
    from . import commands

    mods = []
    for info in pkgutil.iter_modules(commands.__path__):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{commands.__name__}.{info.name}")
        if hasattr(mod, "register"):
            mods.append(mod)
    return sorted(mods, key=lambda m: (getattr(m, "ORDER", 100), m.__name__))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gearcap", description="Acceleration capacity and optimal gear ratios (Chen & Tsai).")
    p.add_argument("--version", action="version", version=f"gearcap {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command")
    for mod in _command_modules():
        mod.register(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except GearcapError as exc:
        if args.debug:
            raise
        msg = " ".join(str(exc).split("\n")).strip() or type(exc).__name__
        print(f"gearcap: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
