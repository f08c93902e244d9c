"""``st3d-ld test``: evaluate a checkpoint on the config's test split (KITTI AP).

Writes ``output/<config stem>/<extra_tag>/eval/<checkpoint stem>/<split>/``: KITTI detection
files in ``final_result/data/``, ``result.json``, ``result.txt``, the resolved ``config.yaml``
and ``log_eval_<time>.txt``. torch is imported inside the handler.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from st3d_plugin.cli.train import add_config_command, read_config, setup_logging
from st3d_plugin.config import naming_the_config


def cmd_test(args: argparse.Namespace) -> int:
    cfg = read_config(args)
    from st3d_plugin.engine.distributed import init_distributed
    from st3d_plugin.engine.pipeline import evaluate_detector, output_dir_for

    context = init_distributed("none")
    split = cfg["DATA_CONFIG"].get("DATA_SPLIT", {}).get("test", "val")
    output_dir = output_dir_for(args.cfg_file, args.extra_tag) / "eval" / Path(args.ckpt).stem / \
        split
    logger = setup_logging(output_dir / f"log_eval_{time.strftime('%Y%m%d-%H%M%S')}.txt", True)
    logger.info("st3d-ld test --cfg_file %s --ckpt %s --set %s", args.cfg_file, args.ckpt,
                " ".join(args.set_cfgs))
    with naming_the_config(args.cfg_file, cfg):
        evaluate_detector(cfg, args.ckpt, output_dir, context.device, batch_size=args.batch_size,
                          workers=args.workers)
    print(f"results in {output_dir / 'result.json'}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = add_config_command(subparsers, "test", "evaluate a checkpoint (KITTI AP)", __doc__)
    parser.add_argument("--ckpt", required=True, help="checkpoint or plain model state dict")
    parser.set_defaults(func=cmd_test)
