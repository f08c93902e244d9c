"""``st3d-ld beams``: label, measure, downsample, preview and plan beams (numpy only, no torch).

Subcommands: label, stats, downsample, preview, plan, profiles. See docs/beams.md.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import sys
from functools import partial
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from st3d_plugin.batch import report, run_items
from st3d_plugin.beams.downsample import downsample_mask, frame_seed, select_points
from st3d_plugin.beams.labelling import METHOD_ALIASES, label_beams, label_with_profile
from st3d_plugin.beams.plan import Stage, parse_mode, plan_stages
from st3d_plugin.beams.pointio import FORMATS, point_format, read_points, write_points
from st3d_plugin.beams.profiles import available_profiles, load_profile
from st3d_plugin.beams.sensor_labeller import SensorLabeller
from st3d_plugin.beams.stats import ScanStats, aggregate, scan_stats
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_bytes, atomic_write_text
from st3d_plugin.malloc import keep_freed_memory

DEFAULT_BEAMS = {"kitti": 64, "nuscenes": 32}
EGO_RANGE_M = {"kitti": 0.0, "nuscenes": 3.0}  # nuScenes sweeps hold returns from the ego car
SUFFIX = {"kitti": ".bin", "nuscenes": ".pcd.bin"}
MANIFEST = "beams_manifest.json"
# what a downsample run records of its progress, beside its parameters: a rerun compares the
# parameters only. "complete" is true only once every input has its output.
MANIFEST_STATUS_KEYS = ("complete", "frames", "failed")


def _ring(points: np.ndarray, fmt: str) -> Optional[np.ndarray]:
    column = point_format(fmt).ring_column
    return None if column is None else points[:, column]


def _beams(args: argparse.Namespace) -> int:
    return args.beams if args.beams is not None else DEFAULT_BEAMS[args.format]


def _scan_files(paths: List[str], fmt: str) -> List[Tuple[Path, Path]]:
    """(file, path relative to its root) for files, folders and KITTI roots (training/velodyne)."""
    found: List[Tuple[Path, Path]] = []
    for raw in paths:
        path = Path(raw)
        if path.is_file():
            found.append((path, Path(path.name)))
            continue
        if not path.is_dir():
            raise InputError(f"{path}: no such file or folder")
        folder = path / "training" / "velodyne"
        folder = folder if folder.is_dir() else path
        files = sorted(folder.glob(f"*{SUFFIX[fmt]}"))
        if not files:
            raise InputError(f"{folder}: no *{SUFFIX[fmt]} scans found")
        found.extend((f, f.relative_to(path)) for f in files)
    return found


def _sensor_labeller(files: List[Tuple[Path, Path]], beams: int,
                     args: argparse.Namespace) -> SensorLabeller:
    """One labeller for a folder of one sensor's scans: the default method is fitted once, on
    the folder's first scan (sorted), and checked on every scan."""
    first, rel = files[0]
    return SensorLabeller(beams, args.method, reference=partial(read_points, first, args.format),
                          reference_name=rel.as_posix(), seed=args.seed,
                          tilt=getattr(args, "tilt", None))


def _fit_reference(labeller: SensorLabeller) -> None:
    """Fit the folder's beam model now: a bad reference scan would fail every frame, so it stops
    the command (exit 2) instead of being listed once per frame."""
    try:
        labeller.fit()
    except InputError as exc:
        raise InputError(f"{exc} (the first scan, on which the beam model of every scan is "
                         "fitted: fix or remove it, or label each scan alone with --method "
                         "kmeans)") from exc


def _add_batch(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fail-fast", action="store_true",
                        help="stop at the first bad input with its error (exit 2); by default "
                             "every good input is done, the bad ones are listed at the end and "
                             "the exit code is 3")


KITTI_LINKED = ("ImageSets", "training/calib", "training/label_2", "training/image_2",
                "training/planes", "kitti_infos_train.pkl", "kitti_infos_val.pkl",
                "kitti_infos_trainval.pkl", "kitti_infos_test.pkl")


def _link_kitti_root(src: Path, dst: Path) -> List[str]:
    """Symlinks from DST to the rest of a KITTI root SRC (split files, calib, labels, images,
    road planes, pcdet's info files), so that ST3D reads DST as a KITTI root of the thinned
    scans. The infos hold no points that the target or evaluation use; the ground-truth
    database (64-beam objects) is not linked. Existing paths are left alone."""
    linked = []
    for rel in KITTI_LINKED:
        target, link = (src / rel).resolve(), dst / rel
        if not target.exists() or link.exists() or link.is_symlink():
            continue
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(target, target_is_directory=target.is_dir())
        linked.append(rel)
    return linked


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", choices=sorted(FORMATS), default="kitti")
    parser.add_argument("--beams", type=int, default=None,
                        help="the source sensor's beam count (default: 64 kitti, 32 nuscenes)")
    parser.add_argument("--method", default="default",
                        help="beam labelling method: default, kmeans, uniform, ring")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tilt", type=_tilt, default=None, metavar="ROLL,PITCH",
                        help="the LiDAR mount's roll and pitch in degrees (calibration), for "
                             "scans stored in a frame whose z is not the spin axis (e.g. a "
                             "vehicle frame); default method only")


def _tilt(text: str):
    try:
        roll, pitch = (float(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--tilt {text!r}: give ROLL,PITCH in degrees "
                                         "(e.g. 0.5,-1.2)") from None
    return (roll, pitch)


def cmd_label(args: argparse.Namespace) -> int:
    missing = None
    if args.profile is not None:  # the profile's laser table names the beams the scan holds
        beams = load_profile(args.profile).beams
        if args.beams is not None and args.beams != beams:
            raise InputError(f"--beams={args.beams} differs from profile {args.profile}'s "
                             f"{beams} lasers")
        if METHOD_ALIASES.get(args.method, args.method) != "offset_lines":
            raise InputError(f"--profile labels with the default method, not --method "
                             f"{args.method}")
        points = read_points(args.file, args.format)
        labels, missing = label_with_profile(points, args.profile, seed=args.seed,
                                             source=str(args.file), tilt=args.tilt)
    elif args.beams is None:
        raise InputError("give --beams N (the sensor's beam count) or --profile NAME (its "
                         "laser table, which also labels scans missing some beams)")
    else:
        points = read_points(args.file, args.format)
        labels = label_beams(points, args.beams, args.method, ring=_ring(points, args.format),
                             seed=args.seed, source=str(args.file), tilt=args.tilt)
    buffer = io.BytesIO()
    np.save(buffer, labels)
    atomic_write_bytes(args.output, buffer.getvalue())
    print(f"{args.output}: {labels.size} labels, {np.unique(labels).size} beams")
    if missing is not None and missing.size:
        print(f"{args.file}: {missing.size} of {beams} lasers of {args.profile} hold no point "
              f"(missing beams: {', '.join(map(str, missing.tolist()))})")
    return 0


def _stats_one(path: Path, fmt: str, min_range: float, labeller: SensorLabeller,
               seed: int) -> ScanStats:
    """One scan's beam statistics, beyond ``min_range`` (the ego car's returns dropped)."""
    points = read_points(path, fmt)
    points = points[np.hypot(points[:, 0], points[:, 1]) > min_range]
    labels = labeller.labels(points, ring=_ring(points, fmt), seed=seed, source=str(path))
    return scan_stats(points, labels, str(path))


def cmd_stats(args: argparse.Namespace) -> int:
    min_range = EGO_RANGE_M[args.format] if args.min_range is None else args.min_range
    files = _scan_files(args.paths, args.format)
    labeller = _sensor_labeller(files, _beams(args), args)
    _fit_reference(labeller)
    measure = partial(_stats_one, fmt=args.format, min_range=min_range, labeller=labeller,
                      seed=args.seed)
    batch = run_items(measure, [path for path, _ in files], [str(path) for path, _ in files],
                      fail_fast=args.fail_fast)
    if not batch.done:
        return report(batch, "scans", "no scan could be measured")
    result = {**aggregate(v for v in batch.values if v is not None), "method": args.method,
              "min_range_m": min_range}
    if not batch.ok:  # measured on the good scans only: say so in the result itself
        result["failed"] = {f.item: f.reason for f in batch.failures}
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {len(value) if key == 'failed' else value}")  # listed on stderr
    return report(batch, "scans", "the statistics above are of the other scans")


def _stage(args: argparse.Namespace) -> Tuple[Stage, int]:
    if args.target_profile is not None:
        if args.mode is not None:
            raise InputError("give either --mode or --target-profile, not both")
        if args.source_profile is None:
            raise InputError("--target-profile needs --source-profile (Eq. 2 compares the two)")
        stage = plan_stages(args.source_profile, args.target_profile).final
        if args.beams is not None and args.beams != stage.source_beams:
            raise InputError(f"--beams={args.beams} differs from the source profile's "
                             f"{stage.source_beams} beams")
        return stage, stage.source_beams
    if args.mode is None:
        raise InputError("give --mode (e.g. 16*) or --target-profile with --source-profile")
    beams = args.beams if args.beams is not None else (
        load_profile(args.source_profile).beams if args.source_profile else DEFAULT_BEAMS[args.format])
    return parse_mode(args.mode, beams), beams


_WORKER: Dict[str, SensorLabeller] = {}  # this process's labeller, set by _init_worker


def _init_worker(labeller: SensorLabeller) -> None:
    keep_freed_memory()  # a frame's ~0.5 MB arrays, reused frame after frame
    _WORKER["labeller"] = labeller


def _downsample_one(job: Tuple[str, str, str, Stage, int]) -> bool:
    """One frame, for the Pool: read, label, downsample, write atomically. True when the
    folder's beam model did not cover the frame and it was fitted on its own."""
    src, dst, fmt, stage, seed = job
    labeller = _WORKER["labeller"]
    refits = labeller.refits
    points = read_points(src, fmt)
    labels = labeller.labels(points, ring=_ring(points, fmt), seed=seed, source=src)
    keep = select_points(points, labels, stage, seed=seed, source=src)  # points read valid
    write_points(dst, np.compress(keep, points, axis=0))  # 7x faster than points[keep]
    return labeller.refits > refits


def _manifest(args: argparse.Namespace, stage: Stage, beams: int,
              labeller: SensorLabeller) -> dict:
    return {"command": "st3d-ld beams downsample", "format": args.format, "source_beams": beams,
            "mode": stage.name, "beam_stride": stage.beam_stride,
            "point_stride": stage.point_stride, "method": args.method, "seed": args.seed,
            "labelling": labeller.describe()}


def _write_manifest(path: Path, manifest: dict) -> None:
    atomic_write_text(path, json.dumps(manifest, indent=2) + "\n")


def cmd_downsample(args: argparse.Namespace) -> int:
    keep_freed_memory()  # a frame's ~0.5 MB arrays, reused frame after frame
    stage, beams = _stage(args)
    files = _scan_files([args.src], args.format)
    dst = Path(args.output)
    manifest_path = dst / MANIFEST
    labeller = _sensor_labeller(files, beams, args)
    manifest = _manifest(args, stage, beams, labeller)
    if manifest_path.is_file() and not args.overwrite:
        try:
            previous = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{manifest_path}: unreadable manifest ({exc}); pass --overwrite")
        previous = {k: v for k, v in previous.items() if k not in MANIFEST_STATUS_KEYS}
        if previous != manifest:
            changed = sorted(k for k in set(previous) | set(manifest)
                             if previous.get(k) != manifest.get(k))
            raise InputError(f"{dst}: holds a downsampling with other parameters {changed} "
                             f"(manifest {previous}); choose another --output or pass --overwrite")
    outputs = [dst / rel for _, rel in files]
    if not manifest_path.is_file() and any(out.is_file() for out in outputs) and not args.overwrite:
        raise InputError(f"{dst}: holds scans but no {MANIFEST}, so their parameters are unknown; "
                         "choose another --output or pass --overwrite")
    if args.overwrite:  # old frames go first, so an interrupted rerun never mixes parameters
        for out in outputs:
            out.unlink(missing_ok=True)
    # not complete until the end: an interrupted or failed run never looks finished
    _write_manifest(manifest_path, {**manifest, "complete": False})
    jobs, names, rels, skipped = [], [], [], 0
    for (src, rel), out in zip(files, outputs):
        if out.is_file():
            skipped += 1
            continue
        jobs.append((str(src), str(out), args.format, stage, frame_seed(rel.as_posix(), args.seed)))
        names.append(str(src))
        rels.append(rel.as_posix())
    bar = None  # --quiet: no bar, and tqdm (~50 ms of imports) is not imported
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=f"downsample {stage.name}", unit="frame",
                   file=sys.stderr)
    if jobs:
        _fit_reference(labeller)  # once here, then shipped to every worker
    try:
        batch = run_items(_downsample_one, jobs, names, fail_fast=args.fail_fast,
                          workers=args.workers, initializer=_init_worker, initargs=(labeller,),
                          on_done=None if bar is None else bar.update)
    finally:
        if bar is not None:
            bar.close()
    refitted = sum(bool(v) for v in batch.values)
    rel_of = dict(zip(names, rels))
    failed = {rel_of[f.item]: f.reason for f in batch.failures}
    _write_manifest(manifest_path, {**manifest, "complete": not failed,
                                    "frames": len(files) - len(failed), "failed": failed})
    print(f"{dst}: {batch.done} frames written, {skipped} already done"
          + (f", {len(failed)} failed" if failed else "")
          + f" ({stage.name} from {beams} beams)")
    src_root = Path(args.src)
    if (src_root / "training" / "velodyne").is_dir() and not args.no_links:
        linked = _link_kitti_root(src_root, dst)
        if linked:
            print(f"{dst}: linked {', '.join(linked)} from {src_root}: a KITTI root of the "
                  "thinned scans")
    if refitted:
        print(f"{dst}: {refitted} frames were not covered by the beam model of "
              f"{labeller.reference_name} (another sensor or mounting?) and were labelled by a "
              "fit of their own")
    return report(batch, "frames", f"{dst} is incomplete ({MANIFEST} lists the failed frames): "
                                   "fix or remove them and rerun, which makes only the missing "
                                   "frames")


def cmd_preview(args: argparse.Namespace) -> int:
    from st3d_plugin.beams.preview import render_preview

    points = read_points(args.file, args.format)
    beams = _beams(args)
    stage = parse_mode(args.mode, beams)
    labels = label_beams(points, beams, args.method, ring=_ring(points, args.format),
                         seed=args.seed, source=str(args.file), tilt=args.tilt)
    keep = downsample_mask(points, stage, beams, labels=labels,
                           seed=frame_seed(Path(args.file).name, args.seed), source=str(args.file))
    render_preview(args.output, points, labels, keep,
                   title=f"{Path(args.file).name}: {beams} beams ({args.method}) -> {stage.name}")
    print(f"{args.output}: preview written")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    plan = plan_stages(args.source, args.target)
    print(json.dumps(plan.to_dict()) if args.json else plan.describe())
    return 0


def cmd_profiles(args: argparse.Namespace) -> int:
    for name in available_profiles():
        p = load_profile(name)
        print(f"{name:20s} {p.beams:4d} beams  VFOV [{p.vfov_deg[0]:6.1f}, {p.vfov_deg[1]:5.1f}] "
              f"deg  {p.points_per_beam:5d} points/beam  {p.description}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    beams = subparsers.add_parser("beams", help="beam labelling, statistics, pseudo low-beam data")
    sub = beams.add_subparsers(dest="beams_command", metavar="SUBCOMMAND", required=True)

    p = sub.add_parser("label", help="one beam label per point, saved as .npy")
    p.add_argument("file")
    _add_common(p)
    p.add_argument("--profile", default=None,
                   help="the sensor's profile (name or YAML with SIMULATION.ELEVATION_BLOCKS): "
                        "beams are named by its laser table, so a scan missing some lasers is "
                        "labelled and the missing ones are listed (default method only)")
    p.add_argument("--output", required=True)
    p.set_defaults(func=cmd_label)

    p = sub.add_parser("stats", help="measured beams, VFOV and points per beam (JSON)")
    p.add_argument("paths", nargs="+", metavar="PATH")
    _add_common(p)
    p.add_argument("--min-range", type=float, default=None,
                   help="drop points nearer than this horizontal range (default: 3 m nuscenes "
                        "ego returns, 0 kitti)")
    p.add_argument("--json", action="store_true")
    _add_batch(p)
    p.set_defaults(func=cmd_stats)

    p = sub.add_parser("downsample", help="write pseudo low-beam scans (resumable)")
    p.add_argument("src", help="folder of scans or a KITTI root (training/velodyne)")
    _add_common(p)
    p.add_argument("--mode", default=None, help="32, 32*, 16, 16* (* halves points per beam)")
    p.add_argument("--source-profile", default=None)
    p.add_argument("--target-profile", default=None,
                   help="plan the last stage of Algorithm 1 from the two profiles")
    p.add_argument("--output", required=True)
    p.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)))
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-links", action="store_true",
                   help="for a KITTI root SRC, do not link its ImageSets, calib, labels, images, "
                        "planes and pcdet info files into DST")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_batch(p)
    p.set_defaults(func=cmd_downsample)

    p = sub.add_parser("preview", help="PNG: zenith histogram and original vs pseudo scan")
    p.add_argument("file")
    _add_common(p)
    p.add_argument("--mode", default="16*")
    p.add_argument("--output", required=True)
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("plan", help="Eq. 2 and Algorithm 1's stages for two profiles")
    p.add_argument("--source", required=True)
    p.add_argument("--target", required=True)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("profiles", help="list the built-in sensor profiles")
    p.set_defaults(func=cmd_profiles)
