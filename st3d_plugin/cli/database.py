"""``st3d-ld database``: the ground-truth database that gt_sampling pastes objects from, built once
per split under ROOT/gt_database/ and reused (numpy only). See docs/training.md."""
from __future__ import annotations

import argparse


def cmd_database(args: argparse.Namespace) -> int:
    from st3d_plugin.data.gt_database import build_database

    result = build_database(args.root, args.split, args.classes, workers=args.workers,
                            progress=not args.quiet)
    counts = ", ".join(f"{name} {count}" for name, count in result.counts.items()) or "no objects"
    state = "written" if result.written else "up to date, nothing written"
    print(f"{result.info}: {state} ({counts})")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "database", help="build the ground-truth database for gt_sampling",
        description="Write ROOT/gt_database/{dbinfos,points,ring}_SPLIT.* (OpenPCDet's gt "
                    "database in json and npy): every labelled object's points from the full "
                    "raw scan. Rerunning with an up-to-date database writes nothing.")
    p.add_argument("root", help="KITTI-layout root (ImageSets, training/velodyne, label_2, ...)")
    p.add_argument("--split", default="train", help="split whose frames give the objects")
    p.add_argument("--classes", nargs="+", default=None,
                   help="keep only these classes (default: every class but DontCare)")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_database)
