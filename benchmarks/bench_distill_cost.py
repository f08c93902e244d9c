"""What a LiDAR Distillation step costs against a plain training step, and where it goes.

The main job's model (configs/st3d/ld.yaml: PointPillars on 0.32 m pillars, a 160 x 160 grid,
80 x 80 x 2 anchors, the IoU branch) on the main job's data (the small kitti_like preset's
source, as `st3d-ld run` simulates it), batch 4, 2 torch threads (`st3d-ld run`'s MAIN_THREADS):

- a teacher D0, trained here for --teacher-epochs on that data and cached under --output (or
  --teacher CKPT, e.g. the main job's source model);
- --batches paired batches of the LD stage 64 -> 16* (the teacher reads the full 64-beam scan,
  the student the 16* scan of the same frame under the same augmentation), loaded once;
- one trainer per variant, each student started from the teacher (INIT_STUDENT_FROM_TEACHER):
  plain training, and distillation (MimicHook, MIMIC_REGION roi) at each --nms setting
  (PRE:POST, default the paper's 9000:512 and the main job's 1024:128; 128 ROIs per frame,
  1:1 fg / bg, NMS threshold 0.8, as configs/ld/sim_kitti_16s.yaml);
- --steps rounds after --warmup, the variants round robin within a round (a drifting machine
  hits all alike), each for --streak steps in a row of which the last is timed: in training a
  step follows a step of its own kind, and a distillation step right after a plain one pays
  about 30 ms more (its teacher's forward pass mostly: the memory the plain step left); each
  step gets the next one's batch as the training loop hands it over (``Trainer.step``'s
  ``upcoming``, for the hooks' ``prefetch``), the timed step too, whose successor's prefetched
  side is then waited for (``MimicHook.after_train``) before the next variant runs; the
  median ms per step of each, and the ratio distillation / plain;
- the distillation steps' parts, timed inside those same steps: the teacher's forward pass
  (VFE, scatter, 2-D backbone), its dense head (convs, and the decoding of every anchor's box
  where the head decodes eagerly; a head that decodes on demand, as ``MimicHook.prepare`` sets
  it, decodes the few boxes the NMS reads inside the NMS), NMS (``select_proposals``), ROI
  sampling (``sample_rois``; ``match_gt`` and ``draw_rois`` after), ROI pooling (both maps,
  forward: ``roi_grid_pool`` before, ``RoIGridSampler`` after), the ROI head (when --roi-head), the
  mimic loss (forward), the hook's rest (moving the teacher's batch, checks), the pooling's
  backward (``RoIGridSampler.transposed_product``; ``grid_sample``'s backward before cannot be
  told apart from the student's), and the student's own step (forward, losses, backward,
  optimiser step) = the step minus all of those. Each part's time is its own, without the
  parts it calls. Parts that run on the hook's worker thread are timed there and listed with
  "[worker thread, overlapped]": the NMS and the matching (``MimicHook.before_step``: during
  the student's forward pass) and, where the hook prefetches, the teacher's forward pass and
  head too (``MimicHook.prefetch``: during the step before); the step pays only for "waiting
  for the worker (the teacher's side)" (and for sharing the cores).

``--against-tree PATH`` measures PATH's ``st3d_plugin`` too (PATH holds ``st3d_plugin/`` and
``configs/``: a copy of the tree as it was, for a before / after table), ``--against REV``
commit REV's (``git archive`` into a temporary folder): ``--rounds`` alternating runs of that
tree and this one, each in its own process with the package first on the path, on the same
teacher, data and batches; every number is the median over the rounds.

    python benchmarks/bench_distill_cost.py
    python benchmarks/bench_distill_cost.py --teacher CKPT --against 299e005 --rounds 3

The exact command line is printed with the tables; ``--json`` prints one JSON object last.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import shlex
import statistics
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_train_step import DEFAULT_DATA  # noqa: E402  (the main job's simulated source)

DEFAULT_CONFIG = REPO / "configs" / "st3d" / "ld.yaml"  # the main job's LD row
PAPER = (9000, 512)
MAIN_JOB = (1024, 128)  # configs/run/default.yaml SET
PARTS = ("teacher forward (VFE, scatter, 2-D backbone)",
         "teacher dense head (convs, eager box decoding)",
         "NMS (select_proposals)",
         "ROI sampling (match_gt, draw_rois)",
         "ROI pooling, forward (both maps)",
         "ROI head",
         "mimic loss, forward",
         "hook, rest (teacher batch to device, checks)",
         "ROI pooling, backward (in the student's backward pass)",
         "student's own step (forward, losses, backward, optimiser)",
         "waiting for the worker (the teacher's side)")
STEP_PARTS = PARTS[:9] + PARTS[10:]  # timed inside the step; PARTS[9] is the remainder
WORKER = " [worker thread, overlapped]"  # a part timed on the hook's worker thread
WORKER_PARTS = tuple(p + WORKER for p in PARTS[:4])  # those that may run there


def _nms_setting(text: str) -> Tuple[int, int]:
    pre, _, post = text.partition(":")
    return int(pre), int(post)


def _config(args: argparse.Namespace):
    from st3d_plugin.config import load_config

    cfg = load_config(Path(args.config))
    cfg.DATA_CONFIG.DATA_PATH = str(args.data)
    return cfg


def _teacher(args: argparse.Namespace) -> Path:
    """--teacher, or a teacher trained here on the data for --teacher-epochs (resumes)."""
    if args.teacher:
        return Path(args.teacher)
    import torch

    from st3d_plugin.engine.distributed import DistContext
    from st3d_plugin.engine.options import TrainOptions
    from st3d_plugin.engine.pipeline import train_detector

    out = args.output / f"teacher_e{args.teacher_epochs}"
    ckpt = out / "ckpt" / f"checkpoint_epoch_{args.teacher_epochs}.pth"
    if not ckpt.exists():
        print(f"training the teacher: {args.teacher_epochs} epochs -> {ckpt}", file=sys.stderr,
              flush=True)
        options = TrainOptions(DistContext(0, 1, torch.device("cpu")), batch_size=args.batch_size,
                               workers=2, seed=666, progress=False)
        train_detector(_config(args), out, options, epochs=args.teacher_epochs)
    return ckpt


def _batches(args: argparse.Namespace, cfg: Any) -> Tuple[Any, List[Dict[str, Any]]]:
    from st3d_plugin.data.loader import build_dataloader
    from st3d_plugin.data.paired import MiddleDomainDataset, paired_loader
    from st3d_plugin.distill.progressive import plan_from_config, resolve_ld_config

    ld = resolve_ld_config(cfg.LIDAR_DISTILL)
    final = plan_from_config(ld)[1][-1]
    base, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, args.batch_size,
                                       training=True, workers=0, seed=0)
    paired = paired_loader(loader, MiddleDomainDataset(base, final, beam_labels=ld.BEAM_LABELS,
                                                       seed=0))
    batches = []
    for batch in paired:
        batches.append(batch)
        if len(batches) == args.batches:
            break
    return base, batches


def _copy(batch: Dict[str, Any]) -> Dict[str, Any]:
    """A fresh dict per step (the step writes its outputs into the batch)."""
    out = dict(batch)
    if "teacher" in out:
        out["teacher"] = dict(out["teacher"])
    return out


class _Parts:
    """Exclusive seconds of each part of the current step (a part called inside another counts
    for itself only), from wrappers around the hook's pieces and the teacher's modules. A part
    timed on another thread than the step's (the hook's ROI matching worker) is kept apart,
    under its name plus WORKER: it runs alongside the step's own parts."""

    def __init__(self) -> None:
        self.seconds: Dict[str, float] = defaultdict(float)
        self.hook = 0.0  # MimicHook.before_step and MimicHook.losses, inclusive
        self._local = threading.local()  # each thread's [name, start, seconds of nested parts]
        self._main = threading.get_ident()

    def clear(self) -> None:
        self.seconds.clear()
        self.hook = 0.0

    def _stack(self) -> List[List[Any]]:
        if not hasattr(self._local, "stack"):
            self._local.stack = []
        return self._local.stack

    def enter(self, name: str) -> None:
        self._stack().append([name, time.perf_counter(), 0.0])

    def leave(self) -> float:
        stack = self._stack()
        name, start, nested = stack.pop()
        total = time.perf_counter() - start
        self.seconds[name if threading.get_ident() == self._main else name + WORKER] += \
            total - nested
        if stack:
            stack[-1][2] += total
        return total

    def timed(self, name: str, function: Callable) -> Callable:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            self.enter(name)
            try:
                return function(*args, **kwargs)
            finally:
                seconds = self.leave()
                if name == "hook":
                    self.hook += seconds
        wrapper.bench_timed = True  # type: ignore[attr-defined]
        return wrapper

    def module(self, name: str, module: Any) -> None:
        def done(*_: Any) -> None:  # a forward hook's return value would replace the output
            self.leave()

        module.register_forward_pre_hook(lambda *_: self.enter(name))
        module.register_forward_hook(done)


def _instrument(hook: Any, parts: _Parts) -> None:
    """Wrap the pieces a MimicHook calls (module-level names of st3d_plugin.distill.mimic,
    looked up at call time, and the sampler's methods) and its teacher's modules. Names a
    tree lacks are skipped, so the same benchmark measures the code before and after."""
    import st3d_plugin.distill.mimic as mimic
    import st3d_plugin.distill.roi_pooling as roi_pooling

    for attr, name in (("select_proposals", PARTS[2]), ("sample_rois", PARTS[3]),
                       ("match_gt", PARTS[3]), ("draw_rois", PARTS[3]),
                       ("roi_grid_pool", PARTS[4]), ("roi_mimic_loss", PARTS[6]),
                       ("pooled_distance_loss", PARTS[6]), ("map_mimic_loss", PARTS[6])):
        function = getattr(mimic, attr, None)  # roi_grid_pool: the code before the sampler
        if function is not None and not getattr(function, "bench_timed", False):
            setattr(mimic, attr, parts.timed(name, function))
    sampler = getattr(roi_pooling, "RoIGridSampler", None)  # the sparse sampling (after)
    if sampler is not None and not getattr(sampler.product, "bench_timed", False):
        for attr, name in (("__init__", PARTS[4]), ("product", PARTS[4]),
                           ("transposed_product", PARTS[8])):
            setattr(sampler, attr, parts.timed(name, getattr(sampler, attr)))
    hook._roi_head_losses = parts.timed(PARTS[5], hook._roi_head_losses)
    teacher = hook.teacher
    if hasattr(teacher, "dense_head"):
        for attr in ("vfe", "map_to_bev_module", "backbone_2d"):
            parts.module(PARTS[0], getattr(teacher, attr))
        parts.module(PARTS[1], teacher.dense_head)
    else:
        parts.module(PARTS[0], teacher)
    hook.losses = parts.timed("hook", hook.losses)
    if hasattr(hook, "_collect_pending"):  # the teacher's side started before the forward pass
        hook.before_step = parts.timed("hook", hook.before_step)
        hook._collect_pending = parts.timed(PARTS[10], hook._collect_pending)


def measure(args: argparse.Namespace) -> Dict[str, Any]:
    """Median ms per step of each variant, and the distillation steps' parts."""
    import torch

    import st3d_plugin
    from st3d_plugin.distill.mimic import MimicHook
    from st3d_plugin.engine.distributed import DistContext
    from st3d_plugin.engine.factory import build_trainer
    from st3d_plugin.engine.options import TrainOptions
    from st3d_plugin.engine.pipeline import load_weights
    from st3d_plugin.engine.trainer import Trainer
    from st3d_plugin.models.build import build_detector

    torch.set_num_threads(args.threads)
    cfg = _config(args)
    base, batches = _batches(args, cfg)
    teacher_ckpt = _teacher(args)
    device = torch.device("cpu")
    options = TrainOptions(DistContext(0, 1, device), batch_size=args.batch_size, workers=0,
                           progress=False, ckpt_save_interval_minutes=0)
    variants: Dict[str, Any] = {}
    parts = _Parts()  # one accumulator: the steps run one after another
    distilled: List[str] = []
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as folder:
        settings = [("plain", None)] + [(f"distill {pre} -> {post}", (pre, post))
                                        for pre, post in args.nms]
        for name, nms in settings:
            model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), base).to(device)
            load_weights(model, teacher_ckpt)  # INIT_STUDENT_FROM_TEACHER
            hooks = []
            if nms is not None:
                teacher = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), base)
                load_weights(teacher, teacher_ckpt)
                distill = dict(cfg.LIDAR_DISTILL.DISTILL, NMS_PRE_MAXSIZE=nms[0],
                               NMS_POST_MAXSIZE=nms[1])
                if args.roi_head:
                    distill["ROI_HEAD"] = {"ENABLED": True}
                hooks = [MimicHook(teacher, distill, point_cloud_range=list(base.point_cloud_range),
                                   voxel_size=list(base.voxel_size))]
            trainer = build_trainer(model, batches, cfg.OPTIMIZATION, 10, Path(folder) / name,
                                    options, hooks=hooks)
            for hook in hooks:
                hook.bind(trainer)
                hook.before_train()
                _instrument(hook, parts)
                distilled.append(name)
            model.train()
            variants[name] = trainer
        times: Dict[str, List[float]] = {name: [] for name in variants}
        cpu_times: Dict[str, List[float]] = {name: [] for name in variants}  # all threads'
        split: Dict[str, Dict[str, List[float]]] = {name: defaultdict(list) for name in distilled}
        hands_over = "upcoming" in inspect.signature(Trainer.step).parameters  # a tree before
        for step in range(args.warmup + args.steps):
            batch = batches[step % len(batches)]
            for name, trainer in variants.items():
                streak = [_copy(batch) for _ in range(args.streak + 1)]
                for current, upcoming in zip(streak, streak[1:]):  # the last one timed
                    parts.clear()
                    start, cpu_start = time.perf_counter(), time.process_time()
                    if hands_over:
                        trainer.step(trainer.model, current, upcoming)
                    else:
                        trainer.step(trainer.model, current)
                    seconds = time.perf_counter() - start
                    cpu_seconds = time.process_time() - cpu_start
                for hook in trainer.hooks if hands_over else ():
                    hook.after_train()  # the last upcoming's side, waited for, not timed
                if step < args.warmup:
                    continue
                times[name].append(1000 * seconds)
                cpu_times[name].append(1000 * cpu_seconds)
                if name in split:
                    measured = parts.seconds
                    measured[PARTS[7]] = measured.pop("hook", 0.0)  # the hook's own lines
                    for part in STEP_PARTS + WORKER_PARTS:
                        split[name][part].append(1000 * measured[part])
                    split[name][PARTS[9]].append(
                        1000 * (seconds - parts.hook - measured[PARTS[8]]))
    median = {name: statistics.median(values) for name, values in times.items()}
    return {
        "package": str(Path(st3d_plugin.__file__).parent),
        "teacher": str(teacher_ckpt),
        "ms_per_step": median,
        "cpu_ms_per_step": {name: statistics.median(v) for name, v in cpu_times.items()},
        "ratio": {name: median[name] / median["plain"] for name in median if name != "plain"},
        "parts_ms": {name: {part: statistics.median(values) for part, values in rows.items()}
                     for name, rows in split.items()},
        "steps": {name: values for name, values in times.items()},
    }


def _table(result: Dict[str, Any], label: str) -> str:
    names = list(result["ms_per_step"])
    distill = [n for n in names if n != "plain"]
    lines = [f"{label}: {result['package']}",
             "| part (median ms per step) | " + " | ".join(distill) + " |",
             "|---|" + "---|" * len(distill)]
    rows = [p for p in PARTS + WORKER_PARTS
            if p in result["parts_ms"][distill[0]]]  # a tree measured before has fewer
    for part in rows:
        lines.append(f"| {part} | " + " | ".join(f"{result['parts_ms'][n][part]:.0f}"
                                                 for n in distill) + " |")
    lines.append("| **distillation step** | " + " | ".join(
        f"**{result['ms_per_step'][n]:.0f}**" for n in distill) + " |")
    lines.append("| plain step | " + " | ".join(
        f"{result['ms_per_step']['plain']:.0f}" for _ in distill) + " |")
    if "cpu_ms_per_step" in result:  # how much of the 2 cores each kind of step keeps busy
        cpu, wall = result["cpu_ms_per_step"], result["ms_per_step"]

        def busy(name: str) -> str:
            return f"{cpu[name]:.0f} ({cpu[name] / wall[name]:.2f})"

        lines.append("| CPU ms of all threads: plain step, distillation step (cores busy) | "
                     + " | ".join(f"{busy('plain')}, {busy(n)}" for n in distill) + " |")
    lines.append("| **ratio distillation / plain** | " + " | ".join(
        f"**{result['ratio'][n]:.2f}x**" for n in distill) + " |")
    for n in distill if "rounds" in result else ():  # the spread the median hides
        ratios = sorted(r["ratio"][n] for r in result["rounds"])
        lines.append(f"rounds at {n}: " + " / ".join(f"{r:.2f}" for r in ratios)
                     + f" (min {ratios[0]:.2f}, max {ratios[-1]:.2f})")
    return "\n".join(lines)


def _subprocess(tree: Path, args: argparse.Namespace, teacher: Path) -> Dict[str, Any]:
    """One measurement with ``tree``'s package first on the path, in a fresh process."""
    command = [sys.executable, str(Path(__file__).resolve()), "--json", "--quiet",
               "--config", str(Path(args.config).resolve()), "--data", str(args.data.resolve()),
               "--teacher", str(teacher.resolve()), "--steps", str(args.steps),
               "--warmup", str(args.warmup), "--streak", str(args.streak),
               "--batches", str(args.batches),
               "--batch-size", str(args.batch_size), "--threads", str(args.threads),
               "--nms", *[f"{pre}:{post}" for pre, post in args.nms]] + \
        (["--roi-head"] if args.roi_head else [])
    env = {**os.environ, "PYTHONPATH": str(tree)}
    result = subprocess.run(command, env=env, cwd=tree, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"{tree}: {result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])["this"]


def _median_of(runs: List[Dict[str, Any]]) -> Dict[str, Any]:
    """The per-round medians' median, key by key; the rounds' ratios kept."""
    first = runs[0]
    return {
        "package": first["package"], "teacher": first["teacher"],
        "ms_per_step": {n: statistics.median(r["ms_per_step"][n] for r in runs)
                        for n in first["ms_per_step"]},
        "cpu_ms_per_step": {n: statistics.median(r["cpu_ms_per_step"][n] for r in runs)
                            for n in first["cpu_ms_per_step"]},
        "ratio": {n: statistics.median(r["ratio"][n] for r in runs) for n in first["ratio"]},
        "parts_ms": {n: {p: statistics.median(r["parts_ms"][n][p] for r in runs)
                         for p in first["parts_ms"][n]} for n in first["parts_ms"]},
        "rounds": [{"ms_per_step": r["ms_per_step"], "ratio": r["ratio"]} for r in runs],
    }


def compare(tree: Path, args: argparse.Namespace, teacher: Path) -> Dict[str, Any]:
    """--rounds alternating runs of ``tree``'s package and this one's, each in its own process
    (a drifting machine hits both alike)."""
    this, other = [], []
    for _ in range(args.rounds):
        other.append(_subprocess(tree, args, teacher))
        this.append(_subprocess(REPO, args, teacher))
    return {"this": _median_of(this), "against": _median_of(other)}


def _archive(rev: str, folder: Path) -> Path:
    """Commit ``rev``'s files in ``folder`` (``git archive``, no worktree to clean up)."""
    archive = folder / "tree.tar"
    with open(archive, "wb") as handle:
        subprocess.run(["git", "-C", str(REPO), "archive", rev], stdout=handle, check=True)
    tree = folder / "tree"
    with tarfile.open(archive) as tar:
        tar.extractall(tree, filter="data")
    return tree


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help="a KITTI-layout root (default: the main job's simulated source)")
    parser.add_argument("--teacher", default=None, help="the teacher's checkpoint (default: "
                        "train one for --teacher-epochs under --output)")
    parser.add_argument("--teacher-epochs", type=int, default=6)
    parser.add_argument("--output", type=Path, default=REPO / "output" / "bench_distill_cost")
    parser.add_argument("--nms", type=_nms_setting, nargs="+", default=[PAPER, MAIN_JOB],
                        metavar="PRE:POST", help="DISTILL.NMS_PRE_MAXSIZE:NMS_POST_MAXSIZE "
                        "settings (default: the paper's 9000:512, the main job's 1024:128)")
    parser.add_argument("--roi-head", action="store_true", help="DISTILL.ROI_HEAD.ENABLED")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--streak", type=int, default=2,
                        help="steps of a variant in a row per round, the last one timed")
    parser.add_argument("--batches", type=int, default=4, help="distinct paired batches, cycled")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (MAIN_THREADS)")
    parser.add_argument("--against-tree", type=Path, default=None, metavar="PATH",
                        help="also measure with PATH/st3d_plugin (a copy of the package)")
    parser.add_argument("--against", default=None, metavar="REV",
                        help="also measure with commit REV's package")
    parser.add_argument("--rounds", type=int, default=3,
                        help="alternating runs of each tree (--against, --against-tree)")
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    parser.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not (args.data / "ImageSets").is_dir():
        raise SystemExit(f"{args.data}: no KITTI-layout set; make it with `st3d-ld simulate "
                         "--preset kitti_like --size small`")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `st3d-ld run`
    command = "python benchmarks/bench_distill_cost.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    report: Dict[str, Any] = {"command": command, "config": str(args.config),
                              "batch_size": args.batch_size, "threads": args.threads,
                              "load_average_before": os.getloadavg()[0]}
    if args.against_tree is None and args.against is None:
        report["this"] = measure(args)
    else:
        teacher = _teacher(args)
        if args.against_tree is not None:
            report.update(compare(args.against_tree.resolve(), args, teacher))
        else:
            with tempfile.TemporaryDirectory() as folder:
                report.update(compare(_archive(args.against, Path(folder)), args, teacher))
    report["load_average_after"] = os.getloadavg()[0]  # 1-minute; ~2 = this run alone
    if not args.json and not args.quiet:
        print(command)
        print(f"load average (1 min) before {report['load_average_before']:.2f}, after "
              f"{report['load_average_after']:.2f}")
        if "against" in report:
            print(_table(report["against"], "before (--against)"))
            print()
        print(_table(report["this"], "this tree"))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
