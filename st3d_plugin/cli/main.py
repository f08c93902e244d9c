"""``st3d-ld``: parse, dispatch to a command group, turn input errors into one clear line.

Each group module defines ``add_parser(subparsers)`` and sets ``func`` on its parsers. Group
modules import heavy libraries (torch) only inside their handlers, so ``st3d-ld beams`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Optional, Sequence

from st3d_plugin.errors import InputError, NonFiniteLossError

EXIT_DIVERGED = 4  # a training run stopped on a non-finite loss (2: bad input, 3: some items failed)

COMMAND_GROUPS = (
    "beams",
    "simulate",
    "database",
    "train",
    "test",
    "eval",
    "patch",
    "smoke",
    "run",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="st3d-ld", description="LiDAR Distillation for ST3D-style domain adaptation")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for group in COMMAND_GROUPS:
        importlib.import_module(f"st3d_plugin.cli.{group}").add_parser(subparsers)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"st3d-ld: error: {exc}", file=sys.stderr)
        return 2
    except NonFiniteLossError as exc:
        print(f"st3d-ld: error: {exc}; lower the LR or set OPTIMIZATION.GRAD_NORM_CLIP",
              file=sys.stderr)
        return EXIT_DIVERGED
    except KeyboardInterrupt:
        print("st3d-ld: interrupted; finished outputs are kept, rerun to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
