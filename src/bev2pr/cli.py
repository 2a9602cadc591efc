"""The ``bev2pr`` command."""
from __future__ import annotations

import argparse
import sys

from bev2pr import __version__


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bev2pr", description="BEV-enhanced visual place recognition.")
    parser.add_argument("--version", action="version", version=f"bev2pr {__version__}")
    parser.add_subparsers(dest="command")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
