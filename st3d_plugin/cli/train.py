"""``st3d-ld train``: train a detector from a YAML config, resuming after a kill.

Output as OpenPCDet: ``output/<config stem>/<extra_tag>/`` with ``ckpt/checkpoint_epoch_N.pth``,
``tensorboard/``, ``log_train_<time>.txt`` and the resolved ``config.yaml``. Rerunning the same
command resumes from the newest checkpoint: an epoch's, or ``ckpt/latest_model.pth``, written
every ``--ckpt_save_interval_minutes`` inside an epoch. ``--ckpt`` gives starting weights (a
training checkpoint or a plain state dict). ``--pretrain`` picks the pretraining (default: the
config's PRETRAIN_METHOD, else ``source``). A config with SELF_TRAIN then self-trains on its
DATA_CONFIG_TAR from the pretrained model (or from ``--ckpt``, skipping the pretraining), under
``<output>/self_train/``. Multi-process: ``torchrun --nproc_per_node N -m
st3d_plugin.cli.main train --launcher pytorch ...`` (gloo on CPU, nccl on CUDA).
torch is imported inside the handler so ``st3d-ld`` starts fast.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

from st3d_plugin.config import apply_overrides, load_config, naming_the_config
from st3d_plugin.engine.results_log import RESULTS_LOGGER, is_result  # no torch

LOGGER_NAME = "st3d_plugin"


def add_config_command(subparsers: argparse._SubParsersAction, name: str, summary: str,
                       doc: str) -> argparse.ArgumentParser:
    """A ``train`` / ``test`` parser with the arguments they share."""
    parser = subparsers.add_parser(name, help=summary, description=doc,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cfg_file", required=True, help="YAML config (CLASS_NAMES, DATA_CONFIG, "
                        "MODEL, OPTIMIZATION), _BASE_CONFIG_ allowed")
    parser.add_argument("--set", dest="set_cfgs", nargs="+", action="extend", default=[],
                        metavar="KEY VALUE",
                        help="override config keys, e.g. --set OPTIMIZATION.LR 0.001 "
                        "DATA_CONFIG.DATA_PATH data/sim/x (unknown keys are an error)")
    parser.add_argument("--extra_tag", default="default", help="output sub-folder name")
    parser.add_argument("--batch_size", type=int, default=None,
                        help="total batch size over all processes "
                        "(default: OPTIMIZATION.BATCH_SIZE_PER_GPU per process)")
    parser.add_argument("--workers", type=int, default=2, help="data-loader worker processes")
    return parser


def read_config(args: argparse.Namespace) -> Any:
    return apply_overrides(load_config(args.cfg_file), args.set_cfgs)


class _Stdout(logging.Handler):
    """Records as they are on the current ``sys.stdout`` (looked up per record, so a
    redirected stdout gets them)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stdout.write(self.format(record) + "\n")
            sys.stdout.flush()
        except Exception:  # logging's own rule: a broken stream must not end the run
            self.handleError(record)


def _replace_handlers(logger: logging.Logger, handlers: list) -> None:
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
        handler.close()
    for handler in handlers:
        logger.addHandler(handler)


def setup_logging(log_file: Path, is_main: bool) -> logging.Logger:
    """INFO to the console (stderr) and ``log_file`` on rank 0; other ranks print warnings
    only. Results (evaluation tables, an LD run's summary: ``engine.results_log``) go to stdout
    as they are, and to ``log_file``, not to the stderr console."""
    logger = logging.getLogger(LOGGER_NAME)
    logger.setLevel(logging.INFO if is_main else logging.WARNING)
    formatter = logging.Formatter("%(asctime)s %(levelname)s %(message)s")
    console = logging.StreamHandler()
    console.addFilter(lambda record: not is_result(record))
    handlers: list = [console]
    if is_main:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(log_file))
    for handler in handlers:
        handler.setFormatter(formatter)
    _replace_handlers(logger, handlers)
    _replace_handlers(logging.getLogger(RESULTS_LOGGER), [_Stdout()])
    return logger


def minutes(text: str) -> float:
    """An argparse type: a number of minutes >= 0 (fractions allowed)."""
    value = float(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r} should be a number of minutes >= 0")
    return value


def _train(cfg: Any, args: argparse.Namespace, method: Any, output_dir: Path, options: Any,
           self_training: bool) -> str:
    """The pretraining, then the self-training if the config has one; the message to show."""
    from st3d_plugin.pretrain import PretrainJob

    if self_training and args.ckpt is not None:
        pretrained, message = Path(args.ckpt), f"self-training from --ckpt {args.ckpt}"
    else:
        result = method(PretrainJob(cfg, output_dir, options, epochs=args.epochs,
                                    init_ckpt=args.ckpt, stage_ckpt=args.stage_ckpt))
        pretrained, message = result.checkpoint, result.message
    if self_training:
        from st3d_plugin.selftrain.loop import self_train

        if options.context.is_main:
            print(message)
        adapted = self_train(cfg, pretrained, output_dir / "self_train", options)
        message = f"self-training done; final model {adapted.checkpoint}"
    return message


def cmd_train(args: argparse.Namespace) -> int:
    cfg = read_config(args)
    from st3d_plugin.engine.distributed import init_distributed, shutdown_distributed
    from st3d_plugin.engine.options import TrainOptions
    from st3d_plugin.engine.pipeline import output_dir_for
    from st3d_plugin.pretrain import get_method

    self_training = "SELF_TRAIN" in cfg
    method = get_method(args.pretrain or cfg.get("PRETRAIN_METHOD", "source"))

    context = init_distributed(args.launcher)
    output_dir = output_dir_for(args.cfg_file, args.extra_tag)
    logger = setup_logging(output_dir / f"log_train_{time.strftime('%Y%m%d-%H%M%S')}.txt",
                           context.is_main)
    logger.info("st3d-ld train --cfg_file %s --set %s", args.cfg_file, " ".join(args.set_cfgs))
    options = TrainOptions(context, batch_size=args.batch_size, workers=args.workers,
                           seed=args.seed, max_ckpt_save_num=args.max_ckpt_save_num,
                           ckpt_save_interval_minutes=args.ckpt_save_interval_minutes)
    try:
        with naming_the_config(args.cfg_file, cfg):
            message = _train(cfg, args, method, output_dir, options, self_training)
    finally:
        shutdown_distributed()
    if context.is_main:
        print(message)
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = add_config_command(subparsers, "train", "train a detector (resumes after a kill)",
                                __doc__)
    parser.add_argument("--ckpt", default=None, help="starting weights (checkpoint or state dict)")
    parser.add_argument("--epochs", type=int, default=None,
                        help="pretraining epochs (default: OPTIMIZATION.NUM_EPOCHS; the "
                        "self-training's are SELF_TRAIN.OPTIMIZATION.NUM_EPOCHS)")
    parser.add_argument("--launcher", choices=("none", "pytorch"), default="none")
    parser.add_argument("--seed", type=int, default=666)
    parser.add_argument("--max_ckpt_save_num", type=int, default=30,
                        help="keep this many newest epoch checkpoints")
    parser.add_argument("--ckpt_save_interval_minutes", type=minutes, default=5.0,
                        metavar="MINUTES",
                        help="inside an epoch, write ckpt/latest_model.pth this often, so a kill "
                        "loses at most that much (default 5, OpenPCDet's 300 s; 0: off; "
                        "fractions allowed); every stage and the self-training use it")
    parser.add_argument("--pretrain", default=None, metavar="NAME",
                        help="pretraining method (default: the config's PRETRAIN_METHOD, else "
                        "source): source, sn (object-size normalisation, "
                        "SN.SIZE_RES), lidar_distill (progressive LiDAR Distillation, "
                        "LIDAR_DISTILL block), a registered third-party name, or "
                        "module:NAME to import its module first")
    parser.add_argument("--stage_ckpt", type=int, default=None, metavar="EPOCH",
                        help="lidar_distill: the epoch checkpoint each stage hands on and is "
                        "evaluated with (default: its last epoch)")
    parser.set_defaults(func=cmd_train)
