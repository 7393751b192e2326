"""The ``physhmr`` command line. Each area registers its own subcommands.

A module listed in ``COMMAND_MODULES`` exposes ``register(subparsers)`` which adds its
subparser(s) with ``set_defaults(func=callable(args) -> int | None)``.  A module that fails to
import (a missing optional dependency such as torch for ``train``) is reported when its command
is used, not at start-up.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMAND_MODULES: list[str] = [
    "physhmr.sim.cli",
    "physhmr.training.cli",
    "physhmr.runtime.motion_cli",
    "physhmr.runtime.calibrate",
    "physhmr.runtime.pose",
    "physhmr.drivers.cli",
    "physhmr.runtime.run_cli",
    "physhmr.training.bench_quality",
    "physhmr.training.encoder_cli",
]


def command_group(subparsers, name: str, help: str):
    """The sub-subparsers of command ``name`` (``physhmr export ...``), created on first use, so
    several modules can add subcommands to one group in any order."""
    existing = subparsers.choices.get(name)
    if existing is not None:
        return existing._physhmr_group
    parser = subparsers.add_parser(name, help=help)
    group = parser.add_subparsers(dest=f"{name}_what", required=True, metavar="WHAT")
    parser._physhmr_group = group
    return group


class CLIError(Exception):
    """An error meant for the user: printed without a traceback, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="physhmr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    broken: list[tuple[str, str]] = []
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ImportError as exc:  # optional extras (torch) may be absent
            broken.append((name, str(exc)))
            continue
        mod.register(sub)
    parser.set_defaults(_broken=broken)
    return parser


def main(argv: list[str] | None = None) -> int:
    # MuJoCo picks its GL backend when it is first imported, and registering the commands imports it:
    # choose headless EGL now unless the user chose a backend (the passive viewer opens its own window).
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        for name, err in args._broken:
            print(f"note: commands from {name} unavailable: {err}", file=sys.stderr)
        parser.print_help()
        return 1
    try:
        rc = args.func(args)
    except CLIError as exc:
        print(f"physhmr: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("physhmr: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
