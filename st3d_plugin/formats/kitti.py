"""KITTI object-detection text files: ``label_2`` (and detection files with a score column) and
``calib``, plus the camera <-> LiDAR box conversion OpenPCDet uses. numpy only.

Annotations are a dict of arrays in OpenPCDet's ``annos`` layout: ``name``, ``truncated``,
``occluded``, ``alpha``, ``bbox`` (N, 4), ``dimensions`` (N, 3) as (l, h, w), ``location`` (N, 3)
in the rectified camera frame (bottom centre), ``rotation_y`` and, for detections, ``score``.
The file itself stores dimensions as h, w, l, as the official devkit does.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Sequence, Union

import numpy as np

from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.ops.box_np import boxes_to_corners_np, limit_period

PathLike = Union[str, os.PathLike]
Annotations = Dict[str, np.ndarray]

# The devkit's difficulty limits (easy, moderate, hard): an object of a level is taller than
# MIN_HEIGHT pixels in the image and at most MAX_OCCLUSION occluded, MAX_TRUNCATION truncated.
MIN_HEIGHT = (40, 25, 25)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)


@dataclass(frozen=True)
class Calibration:
    """The matrices of a KITTI ``calib`` file that the LiDAR, camera and image frames need."""

    P2: np.ndarray  # (3, 4) left colour camera projection
    R0_rect: np.ndarray  # (3, 3)
    Tr_velo_to_cam: np.ndarray  # (3, 4)

    def lidar_to_rect(self, points: np.ndarray) -> np.ndarray:
        homogeneous = np.hstack([points[:, :3], np.ones((len(points), 1))])
        return (homogeneous @ self.Tr_velo_to_cam.T) @ self.R0_rect.T

    def rect_to_lidar(self, points: np.ndarray) -> np.ndarray:
        velo_to_cam = np.vstack([self.Tr_velo_to_cam, [0.0, 0.0, 0.0, 1.0]])
        rect = np.eye(4)
        rect[:3, :3] = self.R0_rect
        homogeneous = np.hstack([points[:, :3], np.ones((len(points), 1))])
        return (homogeneous @ np.linalg.inv(rect @ velo_to_cam).T)[:, :3]

    def rect_to_image(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depth (N,) of rectified-camera points."""
        homogeneous = np.hstack([points[:, :3], np.ones((len(points), 1))])
        projected = homogeneous @ self.P2.T
        depth = projected[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = projected[:, :2] / depth[:, None]
        return pixels, depth


def read_calib(path: PathLike) -> Calibration:
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{path}: cannot read calib file ({exc.strerror})") from exc
    values: Dict[str, np.ndarray] = {}
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise InputError(f"{path}:{number}: expected 'KEY: numbers', got {line[:40]!r}")
        try:
            values[key.strip()] = np.array(rest.split(), dtype=np.float64)
        except ValueError as exc:
            raise InputError(f"{path}:{number}: non-numeric value in {key.strip()}") from exc
    shapes = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
    matrices = {}
    for key, shape in shapes.items():
        if key not in values:
            raise InputError(f"{path}: calib file lacks {key}")
        if values[key].size != shape[0] * shape[1]:
            raise InputError(f"{path}: {key} has {values[key].size} values, expected "
                             f"{shape[0] * shape[1]}")
        matrices[key] = values[key].reshape(shape)
    return Calibration(**matrices)


def write_calib(path: PathLike, calib: Calibration) -> None:
    """Write a calib file in the official layout (P0..P3 all set to P2, as the simulator has one
    camera; Tr_imu_to_velo is the identity)."""
    def row(matrix: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in np.asarray(matrix).ravel())

    lines = [f"P{i}: {row(calib.P2)}" for i in range(4)]
    lines += [f"R0_rect: {row(calib.R0_rect)}", f"Tr_velo_to_cam: {row(calib.Tr_velo_to_cam)}",
              f"Tr_imu_to_velo: {row(np.eye(4)[:3])}"]
    atomic_write_text(path, "\n".join(lines) + "\n")


def empty_annotations(with_score: bool = False) -> Annotations:
    annos = {"name": np.zeros(0, dtype="<U16"), "truncated": np.zeros(0), "occluded": np.zeros(0),
             "alpha": np.zeros(0), "bbox": np.zeros((0, 4)), "dimensions": np.zeros((0, 3)),
             "location": np.zeros((0, 3)), "rotation_y": np.zeros(0)}
    if with_score:
        annos["score"] = np.zeros(0)
    return annos


def read_label(path: PathLike) -> Annotations:
    """Read a label file (15 columns) or a detection file (16, the last a score)."""
    path = Path(path)
    try:
        lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except OSError as exc:
        raise InputError(f"{path}: cannot read label file ({exc.strerror})") from exc
    if not lines:
        return empty_annotations()
    width = len(lines[0])
    for number, parts in enumerate(lines, 1):
        if len(parts) != width or width not in (15, 16):
            raise InputError(f"{path}:{number}: expected 15 label columns (16 with a score) on "
                             f"every line, found {len(parts)}")
    try:
        numbers = np.array([parts[1:] for parts in lines], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{path}: non-numeric label field ({exc})") from exc
    if not np.isfinite(numbers).all():
        raise InputError(f"{path}: NaN or infinite label field")
    annos = {
        "name": np.array([parts[0] for parts in lines]),
        "truncated": numbers[:, 0], "occluded": numbers[:, 1], "alpha": numbers[:, 2],
        "bbox": numbers[:, 3:7],
        "dimensions": numbers[:, [9, 7, 8]],  # file h, w, l -> l, h, w
        "location": numbers[:, 10:13], "rotation_y": numbers[:, 13],
    }
    if numbers.shape[1] == 15:
        annos["score"] = numbers[:, 14]
    return annos


def format_label_lines(annos: Annotations) -> list[str]:
    lines = []
    for i, name in enumerate(annos["name"]):
        l, h, w = annos["dimensions"][i]
        fields = [f"{annos['truncated'][i]:.2f}", f"{int(annos['occluded'][i])}",
                  f"{annos['alpha'][i]:.2f}", *(f"{v:.2f}" for v in annos["bbox"][i]),
                  f"{h:.2f}", f"{w:.2f}", f"{l:.2f}", *(f"{v:.2f}" for v in annos["location"][i]),
                  f"{annos['rotation_y'][i]:.2f}"]
        if "score" in annos:
            fields.append(f"{annos['score'][i]:.4f}")
        lines.append(" ".join([str(name), *fields]))
    return lines


def difficulty_levels(annos: Annotations) -> np.ndarray:
    """Each object's KITTI difficulty: 0 easy, 1 moderate, 2 hard, -1 none (the easiest level
    whose limits it meets). The limits are the evaluator's, so a database filtered by difficulty
    and the AP of a difficulty count the same objects."""
    height = annos["bbox"][:, 3] - annos["bbox"][:, 1]
    level = np.full(len(height), -1, dtype=np.int64)
    for lvl in reversed(range(len(MIN_HEIGHT))):  # the limits loosen with the level
        meets = ((annos["occluded"] <= MAX_OCCLUSION[lvl])
                 & (annos["truncated"] <= MAX_TRUNCATION[lvl]) & (height > MIN_HEIGHT[lvl]))
        level[meets] = lvl
    return level


def write_label(path: PathLike, annos: Annotations) -> None:
    """Write a label file (or a detection file when ``annos`` has a ``score``) atomically."""
    lines = format_label_lines(annos)
    atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))


def boxes_camera_to_lidar(location: np.ndarray, dimensions_lhw: np.ndarray,
                          rotation_y: np.ndarray, calib: Calibration) -> np.ndarray:
    """Camera boxes (bottom centre, l h w, rotation_y) -> LiDAR boxes [x, y, z, dx, dy, dz, heading]
    with z at the box centre, as OpenPCDet."""
    xyz = calib.rect_to_lidar(location)
    l, h, w = dimensions_lhw[:, 0], dimensions_lhw[:, 1], dimensions_lhw[:, 2]
    xyz[:, 2] += h / 2
    heading = -(np.pi / 2 + rotation_y)
    return np.column_stack([xyz, l, w, h, heading])


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles in [-pi, pi), the range of KITTI's rotation_y and alpha."""
    return limit_period(np.asarray(angle))


def boxes_lidar_to_camera(boxes: np.ndarray, calib: Calibration
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR boxes -> (location bottom centre, dimensions l h w, rotation_y in [-pi, pi)) in the
    camera frame (a detector's heading may lie anywhere; KITTI's files hold [-pi, pi])."""
    bottom = boxes[:, :3].copy()
    bottom[:, 2] -= boxes[:, 5] / 2
    location = calib.lidar_to_rect(bottom)
    dimensions = boxes[:, [3, 5, 4]]
    rotation_y = wrap_angle(-boxes[:, 6] - np.pi / 2)
    return location, dimensions, rotation_y


def observation_angle(boxes: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """KITTI's alpha of LiDAR boxes (the camera's viewing angle removed from rotation_y), in
    [-pi, pi)."""
    return wrap_angle(-np.arctan2(-boxes[:, 1], boxes[:, 0]) + rotation_y)


def fov_mask(points: np.ndarray, calib: Calibration, image_shape: Sequence[int]) -> np.ndarray:
    """Points in front of the camera that project inside the image (height, width), as KITTI
    training keeps."""
    # LiDAR -> image in one affine map, applied column by column (a scan has 100k+ points)
    rect = np.vstack([calib.R0_rect @ calib.Tr_velo_to_cam, [0.0, 0.0, 0.0, 1.0]])
    lidar_to_image = calib.P2 @ rect  # (3, 4)
    u, v, depth = (lidar_to_image[row, 3] + lidar_to_image[row, 0] * points[:, 0]
                   + lidar_to_image[row, 1] * points[:, 1] + lidar_to_image[row, 2] * points[:, 2]
                   for row in range(3))
    height, width = image_shape
    inside = depth > 0
    # u / depth in [0, width) and v / depth in [0, height), without dividing
    inside &= (u >= 0) & (u < width * depth) & (v >= 0) & (v < height * depth)
    return inside


def boxes_to_image(boxes: np.ndarray, calib: Calibration, image_shape: Sequence[int]) -> np.ndarray:
    """(M, 4) 2-D boxes [left, top, right, bottom]: the image hull of the 8 projected corners,
    clipped to the image (OpenPCDet)."""
    if len(boxes) == 0:
        return np.zeros((0, 4))
    corners = boxes_to_corners_np(boxes).reshape(-1, 3)
    pixels, _ = calib.rect_to_image(calib.lidar_to_rect(corners))
    pixels = pixels.reshape(len(boxes), 8, 2)
    height, width = image_shape
    low = np.clip(pixels.min(axis=1), 0, [width - 1, height - 1])
    high = np.clip(pixels.max(axis=1), 0, [width - 1, height - 1])
    return np.column_stack([low, high])
