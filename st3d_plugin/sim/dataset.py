"""Render frames and generate whole KITTI-layout datasets: deterministic per (seed, frame),
resumable, optionally in worker processes. A frame whose generation raises does not stop the
others: they are all written, then ``ItemsFailed`` lists the bad ones (``fail_fast`` for the first
error at once), and the ImageSets, which mark the dataset complete, are not written.

Frame ``i`` of seed ``s`` draws its scene from default_rng([s, i]) and each sensor's noise from
default_rng([s, i, sensor stream]), so any frame can be remade alone (resume, workers) and one
scene can be rendered by several sensors.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Sequence, Union

import numpy as np
from tqdm import tqdm

from st3d_plugin.batch import ItemsFailed, run_items
from st3d_plugin.beams.profiles import SensorProfile
from st3d_plugin.errors import InputError
from st3d_plugin.formats.kitti import Annotations, Calibration, fov_mask
from st3d_plugin.sim.camera import Camera, annotate
from st3d_plugin.sim.kitti_writer import frame_complete, frame_id, write_frame, write_image_sets
from st3d_plugin.sim.lidar import SensorModel, scan, sensor_from_profile, sensor_stream
from st3d_plugin.sim.raycast import Scene
from st3d_plugin.sim.scene import SceneConfig, generate_scene

PathLike = Union[str, os.PathLike]
FOV_MARGIN_RAD = np.radians(12.0)  # the camera sits ahead of the LiDAR: fire a little wider
# camera: points that project into the image (KITTI's FOV_POINTS_ONLY); sector: the camera's
# horizontal field of view at all elevations, so every laser keeps its points (what the beam
# toolkit needs to label and downsample) and a loader's FOV crop is still exact; none: 360 deg.
CROPS = ("camera", "sector", "none")


@dataclass
class Frame:
    points: np.ndarray
    ring: np.ndarray
    annos: Annotations
    boxes: np.ndarray  # (M, 7) LiDAR frame, the labelled objects
    calib: Calibration


def frame_scene(config: SceneConfig, seed: int, index: int) -> Scene:
    return generate_scene(config, np.random.default_rng([seed, index]))


def check_crop(crop: str) -> str:
    if crop not in CROPS:
        raise InputError(f"crop={crop!r} should be one of {list(CROPS)}")
    return crop


def render(scene: Scene, sensor: SensorModel, seed: int, index: int, crop: str = "camera",
           camera: Camera = Camera()) -> Frame:
    """One sensor's view of one scene, with its labels; camera-FOV cropped like KITTI by
    default (see CROPS)."""
    check_crop(crop)
    rng = np.random.default_rng([seed, index, sensor_stream(sensor)])
    window = None
    if crop != "none":
        half = camera.half_fov() + FOV_MARGIN_RAD
        window = (-half, half)
    points, ring = scan(scene, sensor, rng, window)
    annos, boxes, calib = annotate(scene, camera, sensor.mount_height)
    if crop == "camera":
        keep = fov_mask(points, calib, (camera.height, camera.width))
        points, ring = points[keep], ring[keep]
    return Frame(points, ring, annos, boxes, calib)


@dataclass(frozen=True)
class _Job:
    root: str
    sensor: SensorModel
    scene: SceneConfig
    seed: int
    crop: str


def _make(job: _Job, index: int) -> int:
    frame = render(frame_scene(job.scene, job.seed, index), job.sensor, job.seed, index,
                   job.crop)
    write_frame(job.root, index, frame.points, frame.ring, frame.annos, frame.calib)
    return index


def _make_star(args) -> int:
    return _make(*args)


def generate(root: PathLike, sensor: Union[str, SensorProfile], splits: Dict[str, Sequence[int]],
             seed: int, scene: SceneConfig = SceneConfig(), workers: int = 1,
             crop: str = "camera", progress: bool = True, desc: str = "simulate",
             fail_fast: bool = False) -> List[int]:
    """Write every frame of ``splits`` under ``root`` that is not already complete, then the
    ImageSets; returns the frame indices made this call. Raises ``ItemsFailed`` after the good
    frames when some frames failed (their split files are then removed: a rerun makes the
    missing frames and writes them), or the first frame's error at once with ``fail_fast``."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers={workers!r} should be a positive integer")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed={seed!r} should be a non-negative integer")
    indices = sorted({int(i) for split in splits.values() for i in split})
    if not indices:
        raise InputError("no frames to simulate (frames should be >= 1)")
    job = _Job(str(root), sensor_from_profile(sensor), scene, seed, check_crop(crop))
    todo = [i for i in indices if not frame_complete(root, i)]
    bar = tqdm(total=len(indices), initial=len(indices) - len(todo), desc=desc, unit="frame",
               disable=not progress)
    try:
        batch = run_items(_make_star, [(job, i) for i in todo],
                          [f"frame {frame_id(i)}" for i in todo], fail_fast=fail_fast,
                          workers=workers, context="fork", on_done=bar.update)
    finally:
        bar.close()
    if not batch.ok:
        for name in splits:  # stale split files from an earlier run would say "complete"
            (Path(root) / "ImageSets" / f"{name}.txt").unlink(missing_ok=True)
        raise ItemsFailed(batch, "frames")
    write_image_sets(root, {name: list(split) for name, split in splits.items()})
    return todo


def train_val_splits(frames: int, val_fraction: float, first: int = 0
                     ) -> Dict[str, List[int]]:
    """Consecutive frame indices: the first ones train, the last ``val_fraction`` val."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise InputError(f"frames={frames!r} should be a positive integer")
    if not 0.0 <= val_fraction < 1.0:
        raise InputError(f"val_fraction={val_fraction!r} should be in [0, 1)")
    n_val = int(round(frames * val_fraction))
    n_train = frames - n_val
    return {"train": list(range(first, first + n_train)),
            "val": list(range(first + n_train, first + frames))}

