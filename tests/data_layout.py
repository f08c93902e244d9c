"""Tiny KITTI-layout folders for the data-layer tests, written with the project's own writers."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from st3d_plugin.beams.pointio import write_points
from st3d_plugin.formats.kitti import boxes_to_image
from st3d_plugin.formats.kitti import Calibration, boxes_lidar_to_camera, write_calib, write_label

# LiDAR (x forward, y left, z up) -> camera (x right, y down, z forward); a 700 px focal length.
CALIB = Calibration(P2=np.array([[700.0, 0, 621, 0], [0, 700, 187.5, 0], [0, 0, 1, 0]]),
                    R0_rect=np.eye(3),
                    Tr_velo_to_cam=np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]))
CAR = np.array([10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.3])


def frame_points(rng: np.random.Generator, box: np.ndarray = CAR) -> np.ndarray:
    """(N, 4): 300 points inside ``box``, 500 in front of the car, 200 behind it (out of view)."""
    local = rng.uniform(-0.45, 0.45, size=(300, 3)) * box[3:6]
    cos, sin = np.cos(box[6]), np.sin(box[6])
    inside = np.column_stack([local[:, 0] * cos - local[:, 1] * sin + box[0],
                              local[:, 0] * sin + local[:, 1] * cos + box[1], local[:, 2] + box[2]])
    ahead = np.column_stack([rng.uniform(20, 50, 500), rng.uniform(-10, 10, 500),
                             rng.uniform(-2.5, 0.5, 500)])
    behind = np.column_stack([rng.uniform(-30, -5, 200), rng.uniform(-10, 10, 200),
                              rng.uniform(-2, 0, 200)])
    xyz = np.vstack([inside, ahead, behind])
    return np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype(np.float32)


def write_frame(root: Path, frame_id: str, points: np.ndarray, boxes: np.ndarray,
                names: Sequence[str], ring: Optional[np.ndarray] = None) -> None:
    """One frame: LiDAR boxes (M, 7) become a camera-frame label, plus a DontCare row."""
    training = root / "training"
    write_points(training / "velodyne" / f"{frame_id}.bin", points)
    write_calib(training / "calib" / f"{frame_id}.txt", CALIB)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    location, dimensions, rotation_y = boxes_lidar_to_camera(boxes, CALIB)
    count = len(location)
    annos = {"name": np.array(list(names) + ["DontCare"]),
             "truncated": np.r_[np.zeros(count), -1], "occluded": np.r_[np.zeros(count), -1],
             "alpha": np.r_[np.zeros(count), -10],
             "bbox": np.vstack([boxes_to_image(boxes, CALIB, (375, 1242)), [1, 2, 3, 4]]),
             "dimensions": np.vstack([dimensions, [-1, -1, -1]]),
             "location": np.vstack([location, [-1000, -1000, -1000]]),
             "rotation_y": np.r_[rotation_y, -10]}
    write_label(training / "label_2" / f"{frame_id}.txt", annos)
    if ring is not None:
        (training / "ring").mkdir(parents=True, exist_ok=True)
        np.save(training / "ring" / f"{frame_id}.npy", ring)


def make_layout(root: Path, num_frames: int = 4, seed: int = 0, ring: bool = True) -> Path:
    """Frames 000000.. each with one Car, a Van (not a selected class) and a DontCare; ring labels
    0..63 by row; ImageSets train.txt and val.txt both list all frames."""
    rng = np.random.default_rng(seed)
    ids = [f"{i:06d}" for i in range(num_frames)]
    van = np.array([30.0, 6.0, -0.8, 5.0, 2.0, 2.2, -0.5])
    for frame_id in ids:
        points = frame_points(rng)
        rings = (np.arange(len(points)) % 64).astype(np.uint8) if ring else None
        write_frame(root, frame_id, points, np.vstack([CAR, van]), ["Car", "Van"], rings)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    for split in ("train", "val"):
        (root / "ImageSets" / f"{split}.txt").write_text("\n".join(ids) + "\n")
    return root
