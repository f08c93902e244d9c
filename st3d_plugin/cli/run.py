"""``st3d-ld run``: the main job. With no arguments it simulates (or reuses) the default
KITTI-like data and runs direct transfer, ST3D, LD and LD + ST3D for 64 -> 16*, then prints
one table of AP_BEV / AP_3D (R40, moderate, Car IoU 0.7) with each step's wall time.
``--preset benchmark`` runs the full ladder (32, 32*, 16, 16*, cross-sensor; oracle included)
over several seeds and writes docs/benchmark.md and docs/img/benchmark_*.png (``--preset
benchmark_long``: the same at a longer schedule, into docs/benchmark_long.md); ``--preset
ablation`` runs the paper's ablations (variants of the LD row) into docs/ablation.md.

Each step runs in ``OUTPUT/steps/<step>-<identity>/``, named by a digest of what it computes
from, and ``OUTPUT/<preset>/<setting>/seed_<s>/<step>`` links to it: every finished step is
reused, so rerunning the same command after a kill resumes, and a changed config or ``--set``
re-runs exactly the steps that read it. Presets: configs/run/*.yaml.
torch is imported inside the handler so ``st3d-ld`` starts fast.
"""
from __future__ import annotations

import argparse
import logging
import os
import shlex
import sys
from pathlib import Path

from st3d_plugin.cli.train import setup_logging

MAIN_THREADS = 2  # torch threads of the main process; loader workers use 1 each


def cmd_run(args: argparse.Namespace) -> int:
    # before torch starts OpenMP: idle OpenMP threads then sleep instead of spinning, which
    # leaves the cores to the data-loader workers
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from st3d_plugin.errors import InputError
    from st3d_plugin.run import load_run_preset, run_preset, with_options, write_report

    if args.workers < 0 or args.threads < 1:
        raise InputError(f"--workers={args.workers} should be >= 0 and --threads="
                         f"{args.threads} >= 1")
    torch.set_num_threads(args.threads)
    preset = with_options(load_run_preset(args.preset), args.setting, args.seeds, args.methods,
                          args.set)
    output = Path(args.output)
    for handler in setup_logging(output / preset.name / "log_run.txt", True).handlers:
        if not isinstance(handler, logging.FileHandler):
            handler.setLevel(logging.WARNING)  # the console shows the step headers and bars
    report = run_preset(preset, output, args.data_dir, args.workers, not args.quiet)
    reported = preset.name.startswith(("benchmark", "ablation"))
    docs = args.docs if args.docs is not None else ("docs" if reported else None)
    if docs:
        command = "st3d-ld " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        print(f"report: {write_report(report, Path(docs), command)}")
    print(f"tables: {output / preset.name / 'summary.txt'}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("run", help="the main job: direct transfer, ST3D, LD and "
                                   "LD + ST3D in one table (resumes)", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="default",
                        help="run preset in configs/run/: default (64 -> 16*, about 14 min on "
                        "2 cores), tiny (tests), benchmark (the full ladder, about 1 h a seed), "
                        "benchmark_long (the ladder at a longer schedule, for a GPU), ablation (the "
                        "paper's Tables 4-6, variants of the LD row)")
    parser.add_argument("--setting", nargs="+", default=None, metavar="NAME",
                        help="only these settings: kitti_32 kitti_32s kitti_16 kitti_16s cross")
    parser.add_argument("--methods", nargs="+", default=None, metavar="NAME",
                        help="only these rows: source_val direct st3d ld ld_st3d oracle sn, and "
                        "the ablations ld_init ld_single ld_single_init ld_single_gt "
                        "ld_single_all ld_single_w05 ld_single_w2 ld_single_roi64 "
                        "ld_single_roi256 (finished steps are reused)")
    parser.add_argument("--set", nargs="+", default=None, metavar="KEY VALUE",
                        help="config overrides for every step, after the preset's SET (the "
                        "steps that read a changed key re-run, the others are reused)")
    parser.add_argument("--seeds", type=int, default=None, metavar="N",
                        help="number of seeds (default: the preset's)")
    parser.add_argument("--workers", type=int, default=2, help="data-loader worker processes "
                        "(also simulation processes)")
    parser.add_argument("--threads", type=int, default=MAIN_THREADS,
                        help="torch threads of the main process")
    parser.add_argument("--output", default="output/run", help="where the steps' outputs go")
    parser.add_argument("--data-dir", default=None, help="simulated data cache (default: "
                        "$ST3D_LD_DATA_DIR, else data/sim)")
    parser.add_argument("--docs", default=None, help="write DOCS/<preset>.md and plots "
                        "(default: docs for the benchmark and ablation presets, none otherwise)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=cmd_run)
