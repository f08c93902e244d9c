"""Where a KITTI-layout root keeps each frame's files, and the readers that the dataset and the
ground-truth database builder share (numpy only), so both read a frame the same way.

Layout: ROOT/ImageSets/{split}.txt, ROOT/training/{velodyne,label_2,calib}/NNNNNN.*, optional
ROOT/training/ring/NNNNNN.npy (one uint8 laser index per velodyne point, the simulator's).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np

from st3d_plugin.errors import InputError
from st3d_plugin.formats.kitti import Annotations, Calibration, boxes_camera_to_lidar

PathLike = Union[str, os.PathLike]


def split_path(root: PathLike, split: str) -> Path:
    return Path(root) / "ImageSets" / f"{split}.txt"


def read_split(root: PathLike, split: str) -> List[str]:
    """The frame ids a split file lists, in its order."""
    path = split_path(root, split)
    try:
        return [line.strip() for line in path.read_text().splitlines() if line.strip()]
    except OSError as exc:
        raise InputError(f"{path}: cannot read split file ({exc.strerror})") from exc


def frame_file(root: PathLike, folder: str, frame_id: str, suffix: str) -> Path:
    return Path(root) / "training" / folder / f"{frame_id}{suffix}"


def read_ring(path: Path, num_points: int) -> Optional[np.ndarray]:
    """A ring sidecar checked against its scan's length; None when the frame has none."""
    if not path.is_file():
        return None
    try:
        ring = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read ring labels ({exc})") from exc
    if ring.shape != (num_points,):
        raise InputError(f"{path}: ring labels have shape {ring.shape}, expected "
                         f"({num_points},) like the scan")
    return ring


def label_objects(annos: Annotations, calib: Calibration) -> Tuple[np.ndarray, np.ndarray]:
    """The rows of a label that are objects (not DontCare) and their LiDAR boxes (M, 7)."""
    rows = np.flatnonzero(annos["name"] != "DontCare")
    boxes = boxes_camera_to_lidar(annos["location"][rows], annos["dimensions"][rows],
                                  annos["rotation_y"][rows], calib)
    return rows, boxes
