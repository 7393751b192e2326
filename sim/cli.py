"""``physhmr sim ...`` subcommands."""

from __future__ import annotations

import argparse


def _export_mjcf(args: argparse.Namespace) -> int:
    from .humanoid import export_mjcf
    path = export_mjcf(args.out)
    print(f"wrote {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the simulated humanoid")
    s = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)
    e = s.add_parser("export-mjcf", help="write the humanoid's MJCF (built from the skeleton table)")
    e.add_argument("--out", required=True, help="output .xml path")
    e.set_defaults(func=_export_mjcf)
