"""Training throughput of a detector config on a KITTI-layout set, and where a step's time goes.

Two measurements:

- throughput: ``--steps`` training steps as the engine runs them (the real loader with
  ``--workers`` processes, the engine's ``Trainer.step``: forward, losses, backward, gradient
  clipping, the optimiser step), after ``--warmup`` steps; frames per second of wall time;
- per-part profile (``--profile``): the same steps in one process (loader workers 0), timed
  part by part: data loading (reading, augmentation), voxelisation, the forward pass of each
  module, target assignment, the losses, backward and the optimiser step.

``--against REV`` also measures the throughput of another commit of this repository, checked out
into a temporary git worktree and run with that commit's own code on the same config file and
data (rounds alternate between the two, so a drifting machine affects both alike), then prints
the ratio. The config is read by each commit itself, so give one that both commits accept.
``--against-config PATH`` gives the other commit its own config instead: a relative path is read
in that commit's tree, so ``configs/st3d/source_only.yaml`` is the main job's source model as it
was there (the ratio then compares the two main-job models, not only the code).

    python benchmarks/bench_train_step.py --profile
    python benchmarks/bench_train_step.py --against 71d6063 --rounds 3
    python benchmarks/bench_train_step.py --against 71d6063 --against-config configs/st3d/source_only.yaml

Prints one JSON object last (``--json`` prints only that).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Dict, List

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "st3d" / "source_only.yaml"  # the main job's source model
DEFAULT_DATA = REPO / "data" / "sim" / "kitti_like" / "small" / "source"  # `st3d-ld run`'s data


def _setup(args: argparse.Namespace, workers: int):
    import torch

    from st3d_plugin.config import apply_overrides, load_config
    from st3d_plugin.data.loader import build_dataloader
    from st3d_plugin.engine.distributed import DistContext
    from st3d_plugin.engine.optimization import build_optimizer, build_scheduler
    from st3d_plugin.engine.trainer import Trainer
    from st3d_plugin.models.build import build_detector

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = apply_overrides(load_config(Path(args.config)), args.set or [])
    cfg.DATA_CONFIG.DATA_PATH = str(args.data)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, args.batch_size,
                                          training=True, workers=workers)
    model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    scheduler = build_scheduler(optimizer, len(loader), 10, cfg.OPTIMIZATION)
    trainer = Trainer(model, optimizer, scheduler, loader, 10,
                      grad_norm_clip=cfg.OPTIMIZATION.get("GRAD_NORM_CLIP"),
                      context=DistContext(0, 1, torch.device("cpu")), progress=False)
    model.train()
    return cfg, dataset, loader, model, trainer


def throughput(args: argparse.Namespace) -> Dict[str, float]:
    """Frames per second of full training steps through the real loader."""
    _, _, loader, model, trainer = _setup(args, args.workers)
    batches = iter(loader)
    for _ in range(args.warmup):
        trainer.step(model, next(batches))
    frames, start = 0, time.perf_counter()
    for _ in range(args.steps):
        batch = next(batches)
        frames += int(batch["batch_size"])
        trainer.step(model, batch)
    seconds = time.perf_counter() - start
    return {"frames_per_s": frames / seconds, "ms_per_step": 1000 * seconds / args.steps}


class _Timed:
    """The dataset's point processor, timed (mask, shuffle and voxelise)."""

    def __init__(self, processor: Any) -> None:
        self.processor = processor
        self.seconds = 0.0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = self.processor(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.processor, name)


def profile(args: argparse.Namespace) -> Dict[str, float]:
    """Milliseconds per step, part by part, in one process."""
    import numpy as np
    import torch

    from st3d_plugin.data.collate import collate_batch
    from st3d_plugin.engine.device import batch_to_device

    _, dataset, _, model, trainer = _setup(args, 0)
    parts: Dict[str, float] = defaultdict(float)
    order = np.random.default_rng(0).permutation(len(dataset))
    dataset.processor = _Timed(dataset.processor)  # voxelisation, inside __getitem__
    steps = args.warmup + args.steps
    for step in range(steps):
        record = step >= args.warmup
        dataset.processor.seconds = 0.0
        start = time.perf_counter()
        indices = order[step * args.batch_size:(step + 1) * args.batch_size] % len(dataset)
        batch = collate_batch([dataset[int(i)] for i in indices])
        data = time.perf_counter() - start
        batch = batch_to_device(batch, torch.device("cpu"))
        batch["point_cloud_range"], batch["voxel_size"] = model.point_cloud_range, \
            model.voxel_size
        voxelisation = dataset.processor.seconds
        times: Dict[str, float] = {"data loading (read, augment)": data - voxelisation,
                                   "voxelisation": voxelisation}
        for name, module in zip(("vfe", "map_to_bev", "backbone_2d", "dense_head"),
                                model.module_list):
            start = time.perf_counter()
            batch = module(batch)
            times[f"forward: {name}"] = time.perf_counter() - start
        start = time.perf_counter()
        model.dense_head.target_assigner.assign(batch["gt_boxes"])
        times["target assignment"] = time.perf_counter() - start
        start = time.perf_counter()
        losses = model.losses(batch)  # assigns targets again: subtracted below
        times["losses"] = time.perf_counter() - start - times["target assignment"]
        total = torch.stack([v.reshape(()) for v in losses.values()]).sum()
        start = time.perf_counter()
        trainer.optimizer.zero_grad(set_to_none=True)
        total.backward()
        times["backward"] = time.perf_counter() - start
        start = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        trainer.optimizer.step()
        times["optimiser step (clipping included)"] = time.perf_counter() - start
        if record:
            for name, value in times.items():
                parts[name] += value
    out = {name: 1000 * value / args.steps for name, value in parts.items()}
    out["total"] = sum(out.values())
    return out


def _run_other(rev: str, args: argparse.Namespace, tree: Path, config: Path
               ) -> Dict[str, float]:
    command = [sys.executable, str(Path(__file__).resolve()), "--json", "--throughput-only",
               "--config", str(config), "--data", str(args.data.resolve()),
               "--steps", str(args.steps), "--warmup", str(args.warmup), "--batch-size",
               str(args.batch_size), "--workers", str(args.workers), "--threads",
               str(args.threads)] + (["--set", *args.set] if args.set else [])
    env = {**os.environ, "PYTHONPATH": str(tree)}
    result = subprocess.run(command, env=env, cwd=tree, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"{rev}: {result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])["throughput"]


def compare(args: argparse.Namespace) -> Dict[str, Any]:
    """Alternating rounds of this tree's and ``--against``'s throughput."""
    folder = Path(tempfile.mkdtemp(prefix="bench-train-step-"))
    tree = folder / "tree"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree),
                    args.against], check=True, capture_output=True)
    try:
        ours: List[float] = []
        theirs: List[float] = []
        config = Path(args.config).resolve()
        other = Path(args.against_config) if args.against_config else config
        other = other if other.is_absolute() else tree / other
        for _ in range(args.rounds):
            theirs.append(_run_other(args.against, args, tree, other)["frames_per_s"])
            ours.append(_run_other("HEAD tree", args, REPO, config)["frames_per_s"])
        return {"against": args.against, "against_config": str(other.relative_to(tree))
                if other.is_relative_to(tree) else str(other),
                "frames_per_s": statistics.median(ours),
                "frames_per_s_against": statistics.median(theirs),
                "ratio": statistics.median(ours) / statistics.median(theirs),
                "rounds": {"this": ours, "against": theirs}}
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                       capture_output=True)
        shutil.rmtree(folder, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--set", nargs="+", default=None, metavar="KEY VALUE",
                        help="config overrides, as st3d-ld train's --set")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help="a KITTI-layout root (default: the main job's simulated source)")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2, help="loader workers (throughput)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--profile", action="store_true", help="also the per-part profile")
    parser.add_argument("--against", default=None, metavar="REV",
                        help="also measure commit REV's throughput and print the ratio")
    parser.add_argument("--against-config", default=None, metavar="PATH",
                        help="the config --against runs (relative: in that commit's tree)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds (--against)")
    parser.add_argument("--throughput-only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    args = parser.parse_args()
    if not (args.data / "ImageSets").is_dir():
        raise SystemExit(f"{args.data}: no KITTI-layout set; make it with `st3d-ld simulate "
                         "--preset kitti_like --size small`")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `st3d-ld run`
    report: Dict[str, Any] = {"config": str(args.config), "batch_size": args.batch_size,
                              "threads": args.threads, "workers": args.workers}
    if args.against:
        report["compare"] = compare(args)
    else:
        report["throughput"] = throughput(args)
    if args.profile and not args.throughput_only:
        report["profile_ms_per_step"] = profile(args)
    if not args.json:
        if "profile_ms_per_step" in report:
            for name, value in report["profile_ms_per_step"].items():
                print(f"{name:38s} {value:8.1f} ms")
        if "compare" in report:
            c = report["compare"]
            print(f"frames/s: this tree {c['frames_per_s']:.2f} ({args.config}), "
                  f"{c['against']} {c['frames_per_s_against']:.2f} ({c['against_config']}): "
                  f"ratio {c['ratio']:.2f}x")
        else:
            t = report["throughput"]
            print(f"frames/s: {t['frames_per_s']:.2f} ({t['ms_per_step']:.0f} ms a step)")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
