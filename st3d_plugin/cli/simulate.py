"""``st3d-ld simulate``: make a KITTI-layout dataset with the ray-cast LiDAR (numpy only).

Either one sensor (``--sensor PROFILE --frames N --output DIR``), a named preset
(``--preset NAME --size tiny|small|default|benchmark``) into the preset cache, or a picture of one
scene per sensor (``--preview DIR --sensor A,B``). See docs/simulator.md.

A frame whose generation fails does not stop the others: every other frame is written, the bad
ones are listed at the end and the exit code is 3 (``--fail-fast``: stop at the first).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from st3d_plugin.batch import ItemsFailed, report
from st3d_plugin.errors import InputError
from st3d_plugin.sim.dataset import CROPS, frame_scene, generate, render, train_val_splits
from st3d_plugin.sim.lidar import sensor_from_profile
from st3d_plugin.sim.presets import SIZES, available_presets, ensure_preset
from st3d_plugin.sim.scene import SceneConfig


def _preview(args: argparse.Namespace) -> int:
    from st3d_plugin.sim.preview import render_frame_preview

    if args.preset is not None or args.frames is not None or args.output:
        raise InputError("--preview cannot be combined with --preset, --frames or --output")
    if args.frame_index < 0:
        raise InputError(f"--frame-index={args.frame_index} should be >= 0")
    names = [name for name in (args.sensor or "").split(",") if name]
    if not names:
        raise InputError("--preview needs --sensor NAME[,NAME...]")
    sensors = [sensor_from_profile(name) for name in names]
    scene = frame_scene(SceneConfig(), args.seed, args.frame_index)
    for name, sensor in zip(names, sensors):
        frame = render(scene, sensor, args.seed, args.frame_index, crop="none")
        path = Path(args.preview) / f"sim_{sensor.name}.png"
        render_frame_preview(path, frame, f"{sensor.name}: seed {args.seed}, frame "
                                          f"{args.frame_index}, {len(frame.points)} points")
        print(path)
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    if args.preview is not None:
        return _preview(args)
    if args.preset is not None:
        if args.sensor or args.frames is not None or args.output or args.crop != "camera":
            raise InputError("--preset cannot be combined with --sensor, --frames, --output or "
                             "--crop (the preset file sets its crop)")
        if args.fail_fast:
            raise InputError("--fail-fast applies to --sensor/--frames/--output runs only")
        try:
            roots = ensure_preset(args.preset, args.size, args.data_dir, workers=args.workers,
                                  progress=not args.quiet)
        except ItemsFailed as exc:  # the preset's manifest is not written: it is not usable yet
            return report(exc.result, exc.what, f"preset {args.preset!r} is incomplete: rerun "
                                                "to make the missing frames")
        for domain, root in roots.items():
            print(f"{domain}: {root}")
        return 0
    if args.size != "default" or args.data_dir:
        raise InputError("--size and --data-dir apply to --preset only")
    if not args.sensor or args.frames is None or not args.output:
        raise InputError("give --preset NAME, or all of --sensor, --frames and --output")
    splits = train_val_splits(args.frames, args.val_fraction)
    try:
        made = generate(args.output, args.sensor, splits, args.seed, workers=args.workers,
                        crop=args.crop, progress=not args.quiet, fail_fast=args.fail_fast)
    except ItemsFailed as exc:
        batch = exc.result
        print(f"{args.output}: {batch.done} frames made, {args.frames - len(batch.names)} "
              f"reused, {len(batch.failures)} failed")
        return report(batch, exc.what, f"{args.output} is incomplete (no ImageSets): rerun to "
                                       "make the missing frames")
    print(f"{args.output}: {len(made)} frames made, {args.frames - len(made)} reused")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("simulate", help="simulate a KITTI-layout LiDAR dataset")
    p.add_argument("--sensor", help="sensor profile name or YAML path (with a SIMULATION block)")
    p.add_argument("--frames", type=int, help="number of frames")
    p.add_argument("--output", help="dataset root to write (KITTI layout); resumes if present")
    p.add_argument("--seed", type=int, default=0, help="seed; output is deterministic per seed")
    p.add_argument("--val-fraction", type=float, default=0.25,
                   help="last fraction of the frames listed in ImageSets/val.txt")
    p.add_argument("--crop", default="camera", choices=CROPS,
                   help="camera: points in the image (KITTI's FOV crop); sector: the camera's "
                        "azimuth range at all elevations (every laser kept); none: 360 degrees")
    p.add_argument("--preset", help=f"named preset: {available_presets()}")
    p.add_argument("--size", default="default", choices=SIZES, help="preset size")
    p.add_argument("--data-dir", help="preset cache (default $ST3D_LD_DATA_DIR or ./data/sim)")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--preview", metavar="DIR",
                   help="instead: write DIR/sim_SENSOR.png of one scene (frame --frame-index of "
                        "--seed) for each sensor in --sensor A,B,...")
    p.add_argument("--frame-index", type=int, default=0, help="frame shown by --preview")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--fail-fast", action="store_true",
                   help="stop at the first frame whose generation fails, with its error; by "
                        "default every other frame is made, the failed ones are listed at the "
                        "end and the exit code is 3")
    p.set_defaults(func=cmd_simulate)
