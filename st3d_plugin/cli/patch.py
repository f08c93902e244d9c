"""``st3d-ld patch ST3D_DIR [--revert | --check] [--kitti-configs]``: add ``--pretrain`` to an
ST3D checkout's tools/train.py, take it out again, or say whether it is there; with
``--kitti-configs`` also write (or remove) the KITTI -> thinned-KITTI self-training configs. See
patches/README.md.

Exit codes: 0 done (``--check``: applied), 1 ``--check`` found it not applied or outdated,
2 the checkout cannot be patched (the message names the file and the missing anchor).
"""
from __future__ import annotations

import argparse

from st3d_plugin.integrations.st3d_kitti_configs import (CONFIG_DIR, remove_kitti_configs,
                                                        write_kitti_configs)
from st3d_plugin.integrations.st3d_patch import (APPLIED, OUTDATED, TARGET_COMMIT, TARGET_REPO,
                                                 apply_patch, check_patch, revert_patch)


def _kitti_configs(args: argparse.Namespace) -> None:
    results = remove_kitti_configs(args.st3d_dir) if args.revert else \
        write_kitti_configs(args.st3d_dir)
    counts: dict = {}
    for result in results:
        counts[result.status] = counts.get(result.status, 0) + 1
    summary = ", ".join(f"{n} {status}" for status, n in sorted(counts.items()))
    print(f"{args.st3d_dir}/tools/{CONFIG_DIR}: {summary}")


def cmd_patch(args: argparse.Namespace) -> int:
    if args.check:
        result = check_patch(args.st3d_dir)
        print(f"{result.path}: {result.after}")
        return 0 if result.after == APPLIED else 1
    if args.revert:
        result = revert_patch(args.st3d_dir)
        verb = "reverted" if result.changed else "not applied, nothing to revert"
    else:
        result = apply_patch(args.st3d_dir)
        verb = ("already applied, nothing written" if not result.changed
                else "applied (replacing an outdated version)" if result.before == OUTDATED
                else "applied")
    print(f"{result.path}: {verb}")
    if args.kitti_configs:
        _kitti_configs(args)
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "patch", help="add --pretrain to an ST3D checkout's tools/train.py",
        description=f"Insert two marked blocks into ST3D_DIR/tools/train.py ({TARGET_REPO} "
        f"{TARGET_COMMIT[:7]}) so that `python train.py ... --pretrain lidar_distill` runs "
        "st3d_plugin's pretraining before ST3D's training. Idempotent; --revert restores the "
        "file byte for byte.")
    parser.add_argument("st3d_dir", metavar="ST3D_DIR", help="the ST3D checkout (holds tools/)")
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--revert", action="store_true", help="remove the inserted blocks")
    action.add_argument("--check", action="store_true",
                        help="report applied / not applied / outdated; writes nothing")
    parser.add_argument("--kitti-configs", action="store_true",
                        help=f"also write tools/{CONFIG_DIR}/<detector>_st3d_<mode>.yaml, ST3D "
                        "self-training on KITTI thinned to 32, 32*, 16, 16* (with --revert: "
                        "remove them)")
    parser.set_defaults(func=cmd_patch)
