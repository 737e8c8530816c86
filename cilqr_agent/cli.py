"""The ``cilqr-agent`` command line: one entry point with sub-commands, each with ``--help``."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cilqr-agent", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    from . import bench

    p = sub.add_parser("bench", help="solve-time table of the CILQR solver (and IPOPT, with casadi)")
    bench.add_arguments(p)
    p.set_defaults(func=bench.run)

    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
