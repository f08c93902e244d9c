"""``st3d-ld patch ST3D_DIR [--cpu] [--revert | --check] [--kitti-configs]``: add ``--pretrain``
to an ST3D checkout's tools/train.py (with ``--cpu`` also what it needs to run without CUDA),
take it all out again, or say whether it is there; with ``--kitti-configs`` also write (or
remove) the KITTI -> thinned-KITTI configs. See patches/README.md.

Exit codes: 0 done (``--check``: applied), 1 ``--check`` found something not applied or
outdated, 2 the checkout cannot be patched (the message names the file and the missing anchor).
"""
from __future__ import annotations

import argparse
from typing import Dict

from st3d_plugin.integrations.st3d_kitti_configs import (CONFIG_DIR, remove_kitti_configs,
                                                        write_kitti_configs)
from st3d_plugin.integrations.st3d_patch import (APPLIED, OUTDATED, OWN_FILE, TARGET_COMMIT,
                                                 TARGET_REPO, PatchResult, apply_patch,
                                                 check_patch, revert_patch)


def _kitti_configs(args: argparse.Namespace) -> None:
    results = remove_kitti_configs(args.st3d_dir) if args.revert else \
        write_kitti_configs(args.st3d_dir)
    counts: Dict[str, int] = {}
    for result in results:
        counts[result.status] = counts.get(result.status, 0) + 1
    summary = ", ".join(f"{n} {status}" for status, n in sorted(counts.items()))
    print(f"{args.st3d_dir}/tools/{CONFIG_DIR}: {summary}")


def _verb(result: PatchResult, revert: bool) -> str:
    if result.before == OWN_FILE:
        return "the checkout's own, kept"
    if revert:
        return "reverted" if result.changed else "not applied, nothing to revert"
    if not result.changed:
        return "already applied, nothing written"
    return "applied (replacing an outdated version)" if result.before == OUTDATED else "applied"


def cmd_patch(args: argparse.Namespace) -> int:
    if args.check:
        results = check_patch(args.st3d_dir)
        for result in results:
            print(f"{result.path}: {result.after}")
        judged = results if args.cpu else results[:1]  # train.py's comes first
        ok = all(r.after in (APPLIED, OWN_FILE) for r in judged) and \
            (not args.cpu or len(results) == 3)
        return 0 if ok else 1
    results = revert_patch(args.st3d_dir) if args.revert else \
        apply_patch(args.st3d_dir, cpu=args.cpu)
    for result in results:
        print(f"{result.path}: {_verb(result, args.revert)}")
    if args.kitti_configs:
        _kitti_configs(args)
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "patch", help="add --pretrain (and, with --cpu, a CUDA-free run) to an ST3D checkout",
        description=f"Insert marked blocks into ST3D_DIR/tools/train.py ({TARGET_REPO} "
        f"{TARGET_COMMIT[:7]}) so that `python train.py ... --pretrain lidar_distill` runs "
        "st3d_plugin's pretraining before ST3D's training; with --cpu also into "
        "pcdet/__init__.py, so that ST3D's own tools run on a machine without CUDA (CPU "
        "versions of pcdet's extensions, spconv 2's CPU build). Idempotent; --revert restores "
        "every file byte for byte.")
    parser.add_argument("st3d_dir", metavar="ST3D_DIR", help="the ST3D checkout (holds tools/)")
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--revert", action="store_true",
                        help="remove everything the patch added (train.py, --cpu's files)")
    action.add_argument("--check", action="store_true",
                        help="report applied / not applied / outdated; writes nothing")
    parser.add_argument("--cpu", action="store_true",
                        help="also make the checkout run without CUDA (pcdet/__init__.py block, "
                        "pcdet/version.py when missing); needs spconv>=2 (CPU: spconv==2.3.8) "
                        "and, for ST3D's KITTI evaluation, numba")
    parser.add_argument("--kitti-configs", action="store_true",
                        help=f"also write tools/{CONFIG_DIR}/ (Car-only source and self-training "
                        "configs for KITTI thinned to 32, 32*, 16, 16*; with --revert: remove "
                        "them)")
    parser.set_defaults(func=cmd_patch)
