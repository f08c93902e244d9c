"""``st3d-ld smoke ST3D_DIR --detector {pointpillar,second_iou} [--json]``: run ST3D's own
tools end to end on a tiny simulated KITTI set in a copy of the checkout: source training,
``--pretrain lidar_distill`` (64 -> 32 -> 16*), self-training with the memory ensemble, and
test.py's KITTI evaluation (st3d_plugin/integrations/st3d_smoke.py). A few minutes on 2 cores;
the checkout itself is never written to.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_smoke(args: argparse.Namespace) -> int:
    from st3d_plugin.integrations.st3d_smoke import run_smoke

    def say(line: str) -> None:
        if not args.quiet:
            print(f"st3d-ld smoke: {line}", file=sys.stderr if args.json else sys.stdout,
                  flush=True)

    report = run_smoke(args.st3d_dir, args.detector, workdir=args.workdir, keep=args.keep,
                       say=say)
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    stages = ", ".join(f"{s['stage']}: loss_mimic {s['loss_mimic']:.4f}"
                       for s in report["lidar_distill"]["stages"])
    print(f"source on its own val: AP_BEV {report['source']['AP_BEV']:.2f}, "
          f"AP_3D {report['source']['AP_3D']:.2f}")
    print(f"lidar_distill stages: {stages}")
    st = report["self_training"]
    print(f"self-training: pseudo labels at epochs {st['pseudo_label_epochs']}, "
          f"{st['memory_ensemble_updates']} memory-ensemble update(s)")
    print(f"test.py on {report['eval']['split']}: AP_BEV {report['eval']['AP_BEV']:.2f}, "
          f"AP_3D {report['eval']['AP_3D']:.2f}")
    print(f"{report['seconds']:.0f} s")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from st3d_plugin.integrations.st3d_smoke import DETECTORS  # light: no torch import

    parser = subparsers.add_parser(
        "smoke", help="run ST3D's own train.py / test.py end to end with LiDAR Distillation "
        "on a tiny simulated set (CPU: patch the checkout with --cpu first)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("st3d_dir", metavar="ST3D_DIR", help="the ST3D checkout")
    parser.add_argument("--detector", choices=sorted(DETECTORS), default="pointpillar")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--workdir", type=Path, default=None,
                        help="where the temporary copy goes (default: the system's temp dir)")
    parser.add_argument("--keep", action="store_true", help="keep the copy and its outputs")
    parser.add_argument("--quiet", action="store_true", help="no phase lines")
    parser.set_defaults(func=cmd_smoke)
