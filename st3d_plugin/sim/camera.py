"""The simulated front camera: calibration, FOV crop, and KITTI labels with real truncation,
occlusion and hence difficulty.

The camera sits on the car at a fixed place (KITTI's: 0.27 m ahead of the LiDAR axis, 1.65 m
above the ground), so each sensor gets its own Tr_velo_to_cam. Occlusion is measured by casting
one camera ray per ``stride`` pixels through the scene: an object's occluded fraction is
1 - (pixels where it is the nearest surface) / (pixels where it would be hit alone).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from st3d_plugin.formats.kitti import (Annotations, Calibration, boxes_lidar_to_camera,
                                       observation_angle)
from st3d_plugin.ops.box_np import boxes_to_corners_np
from st3d_plugin.sim.raycast import Scene, cast

OCCLUSION_LEVELS = (0.15, 0.5)  # occluded fraction below these: level 0 (fully visible), 1; else 2


@dataclass(frozen=True)
class Camera:
    fx: float = 721.5377
    fy: float = 721.5377
    cx: float = 609.5593
    cy: float = 172.854
    width: int = 1242
    height: int = 375
    position: Tuple[float, float, float] = (0.27, 0.0, 1.65)  # world frame, ground at z = 0
    max_label_distance_m: float = 70.0
    stride: int = 4

    def half_fov(self) -> float:
        """Half the horizontal field of view (rad), the wider side of the principal point."""
        return float(np.arctan(max(self.cx, self.width - self.cx) / self.fx))

    def calibration(self, mount_height: float) -> Calibration:
        """KITTI matrices for a LiDAR whose origin is ``mount_height`` above the ground."""
        cam = np.array(self.position) - np.array([0.0, 0.0, mount_height])
        rot = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        tr = np.hstack([rot, -(rot @ cam)[:, None]])
        p2 = np.array([[self.fx, 0.0, self.cx, 0.0], [0.0, self.fy, self.cy, 0.0],
                       [0.0, 0.0, 1.0, 0.0]])
        return Calibration(P2=p2, R0_rect=np.eye(3), Tr_velo_to_cam=tr)


def visibility(scene: Scene, camera: Camera) -> Tuple[np.ndarray, np.ndarray]:
    """Per group: camera pixels (every ``stride``-th) where it is visible, and where it would
    be visible with nothing in front."""
    u, v = np.meshgrid(np.arange(camera.stride / 2, camera.width, camera.stride),
                       np.arange(camera.stride / 2, camera.height, camera.stride))
    xc, yc = (u.ravel() - camera.cx) / camera.fx, (v.ravel() - camera.cy) / camera.fy
    dirs = np.column_stack([np.ones_like(xc), -xc, -yc])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    order = np.argsort(az, kind="stable")
    origins = np.tile(np.asarray(camera.position, float), (order.size, 1))
    hits = cast(scene, origins, dirs[order], az[order], coverage=True)
    visible = np.bincount(hits.group[hits.group >= 0], minlength=len(scene.groups))
    return visible, hits.coverage


def annotate(scene: Scene, camera: Camera, mount_height: float
             ) -> Tuple[Annotations, np.ndarray, Calibration]:
    """KITTI annotations of the labelled objects the camera sees within the label distance,
    their LiDAR-frame boxes (M, 7) and the calibration for a LiDAR at ``mount_height``."""
    calib = camera.calibration(mount_height)
    idx = np.array([i for i, g in enumerate(scene.groups) if g.label], dtype=np.int64)
    if idx.size == 0:
        boxes = np.zeros((0, 7))
    else:
        boxes = np.array([[*scene.groups[i].center, *(2 * scene.groups[i].half),
                           scene.groups[i].yaw] for i in idx])
        boxes[:, 2] -= mount_height
    corners = boxes_to_corners_np(boxes).reshape(-1, 3)
    pixels, depth = calib.rect_to_image(calib.lidar_to_rect(corners))
    pixels, depth = pixels.reshape(-1, 8, 2), depth.reshape(-1, 8)
    ahead = (depth > 0.1).all(axis=1) & (np.hypot(boxes[:, 0], boxes[:, 1])
                                          <= camera.max_label_distance_m)
    pixels = np.where(ahead[:, None, None], pixels, 0.0)
    full = np.concatenate([pixels.min(axis=1), pixels.max(axis=1)], axis=1)
    clipped = np.column_stack([np.clip(full[:, 0], 0, camera.width - 1),
                               np.clip(full[:, 1], 0, camera.height - 1),
                               np.clip(full[:, 2], 0, camera.width - 1),
                               np.clip(full[:, 3], 0, camera.height - 1)])
    area_full = (full[:, 2] - full[:, 0]) * (full[:, 3] - full[:, 1])
    area_clip = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    visible, alone = visibility(scene, camera)
    visible, alone = visible[idx], alone[idx]
    keep = ahead & (area_clip > 1.0) & (visible > 0)
    occluded_fraction = 1.0 - visible / np.maximum(alone, 1)
    boxes, clipped = boxes[keep], clipped[keep]
    location, dimensions, rotation_y = boxes_lidar_to_camera(boxes, calib)
    annos = {
        "name": np.array([scene.groups[i].label for i in idx[keep]], dtype="<U16"),
        "truncated": np.clip(1.0 - area_clip[keep] / np.maximum(area_full[keep], 1e-9), 0, 1),
        "occluded": np.searchsorted(OCCLUSION_LEVELS, occluded_fraction[keep],
                                    side="right").astype(float),
        "alpha": observation_angle(boxes, rotation_y),
        "bbox": clipped, "dimensions": dimensions, "location": location,
        "rotation_y": rotation_y,
    }
    return annos, boxes, calib
