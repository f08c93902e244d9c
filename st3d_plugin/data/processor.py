"""Point feature encoding and the point processor (range mask, shuffle, pillars), numpy only.

A sample is a dict; its per-point arrays (``points`` and, when present, ``ring``) are always
filtered and permuted together, so the ring sidecar stays aligned with its points. The processor
takes any such dict, so the distillation wrapper runs it on the pseudo low-beam scan as well.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from st3d_plugin.config import KeyTable, resolve_keys
from st3d_plugin.data.config_checks import (check_value, flag, integer, named_entries, names,
                                            numbers_list, resolve_entry, text)
from st3d_plugin.errors import InputError
from st3d_plugin.ops.box_np import boxes_to_corners_np

PER_POINT_KEYS = ("points", "ring")
SRC_FEATURES = ("x", "y", "z", "intensity")


def take_points(sample: Dict[str, Any], index: np.ndarray) -> None:
    """Index every per-point array of ``sample`` in place by the same rows."""
    for key in PER_POINT_KEYS:
        if key in sample:
            sample[key] = sample[key][index]


ENCODING_KEYS: KeyTable = {
    "encoding_type": text("absolute_coordinates_encoding",
                          choices=("absolute_coordinates_encoding",)),
    "src_feature_list": names(SRC_FEATURES, distinct=True, what="the scan's column names"),
    "used_feature_list": names(("x", "y", "z"), distinct=True, what="column names"),
}


class PointFeatureEncoder:
    """absolute_coordinates_encoding: choose columns of the source features by name; x, y, z must
    lead (``use_lead_xyz``). The paper uses x, y, z only across domains (intensity differs)."""

    def __init__(self, encoding_cfg: Optional[Mapping[str, Any]],
                 where: str = "POINT_FEATURE_ENCODING"):
        cfg = resolve_keys(encoding_cfg, ENCODING_KEYS, where)
        self.src = list(cfg.src_feature_list)
        self.used = list(cfg.used_feature_list)
        if self.used[:3] != ["x", "y", "z"]:
            raise InputError(f"{where}.used_feature_list={self.used} should start with x, y, z")
        missing = [name for name in self.used if name not in self.src]
        if missing:
            raise InputError(f"{where}.used_feature_list names {missing}, not in "
                             f"src_feature_list={self.src}")
        self.columns = [self.src.index(name) for name in self.used]

    @property
    def num_point_features(self) -> int:
        return len(self.used)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        if points.shape[1] != len(self.src):
            raise InputError(f"points have {points.shape[1]} columns, src_feature_list="
                             f"{self.src} expects {len(self.src)}")
        return points[:, self.columns]


def points_in_range(points: np.ndarray, point_cloud_range: np.ndarray) -> np.ndarray:
    """Half-open [min, max) on x, y and z, so every kept point falls in a voxel of the grid."""
    inside = np.ones(len(points), bool)
    for axis in range(3):  # column by column, as in points_to_voxels
        inside &= (points[:, axis] >= point_cloud_range[axis]) \
            & (points[:, axis] < point_cloud_range[axis + 3])
    return inside


def boxes_in_range(boxes: np.ndarray, point_cloud_range: np.ndarray) -> np.ndarray:
    """A box is kept while any of its corners lies inside the range in x-y (OpenPCDet)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    corners = boxes_to_corners_np(boxes[:, :7])[..., :2]
    low, high = point_cloud_range[:2], point_cloud_range[3:5]
    return ((corners >= low) & (corners <= high)).all(axis=-1).any(axis=-1)


def points_to_voxels(points: np.ndarray, voxel_size: np.ndarray, point_cloud_range: np.ndarray,
                     max_points_per_voxel: int, max_voxels: int
                     ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group points into voxels (pillars when the z size spans the range).

    Voxels are ordered by their first point, so with shuffled points the cap ``max_voxels`` keeps a
    random subset, as spconv's generator does; within a voxel the first ``max_points_per_voxel``
    points in input order are kept. Returns voxels (V, P, C) zero-padded, coordinates (V, 3) as
    [z, y, x] int32 and point counts (V,) int32. Points outside the range are ignored.
    """
    grid = np.round((point_cloud_range[3:] - point_cloud_range[:3]) / voxel_size).astype(np.int64)
    # column by column: numpy broadcasting over a length-3 last axis is several times slower
    cells = np.empty((len(points), 3), np.int64)
    valid = np.ones(len(points), bool)
    for axis in range(3):
        column = np.floor((points[:, axis] - point_cloud_range[axis]) / voxel_size[axis])
        cells[:, axis] = column
        valid &= (column >= 0) & (column < grid[axis])
    if not valid.all():
        points, cells = points[valid], cells[valid]
    channels = points.shape[1]
    if len(points) == 0:
        return (np.zeros((0, max_points_per_voxel, channels), np.float32),
                np.zeros((0, 3), np.int32), np.zeros(0, np.int32))
    linear = (cells[:, 2] * grid[1] + cells[:, 1]) * grid[0] + cells[:, 0]
    # one stable sort groups the points by cell and keeps input order within a cell
    order = np.argsort(linear, kind="stable")
    sorted_cells = linear[order]
    opens = np.empty(len(order), bool)
    opens[0], opens[1:] = True, sorted_cells[1:] != sorted_cells[:-1]
    group_start = np.flatnonzero(opens)
    group_of_sorted = np.cumsum(opens) - 1
    first = order[group_start]  # each cell's first point in input order
    rank_of_group = np.empty(len(first), np.int64)
    rank_of_group[np.argsort(first)] = np.arange(len(first))
    voxel_of_sorted = rank_of_group[group_of_sorted]  # voxel id by order of first appearance
    slot = np.arange(len(order)) - group_start[group_of_sorted]
    counts = np.empty(len(first), np.int64)
    counts[rank_of_group] = np.diff(np.append(group_start, len(order)))
    num_voxels = min(len(first), max_voxels)
    keep = (slot < max_points_per_voxel) & (voxel_of_sorted < num_voxels)
    voxels = np.zeros((num_voxels * max_points_per_voxel, channels), np.float32)
    voxels[voxel_of_sorted[keep] * max_points_per_voxel + slot[keep]] = points[order[keep]]
    voxels = voxels.reshape(num_voxels, max_points_per_voxel, channels)
    first_points = np.sort(first)[:num_voxels]
    coords = cells[first_points][:, ::-1].astype(np.int32)
    num_points = np.minimum(counts[:num_voxels], max_points_per_voxel).astype(np.int32)
    return voxels, coords, num_points


# each step's keys, types and ranges; the step sees them with defaults filled in
STEP_KEYS: Dict[str, KeyTable] = {
    "mask_points_and_boxes_outside_range": {"REMOVE_OUTSIDE_BOXES": flag(True)},
    "shuffle_points": {"SHUFFLE_ENABLED": {"train": flag(False), "test": flag(False)}},
    "transform_points_to_voxels": {
        "VOXEL_SIZE": numbers_list(3, low=0, low_open=True, note="[x, y, z] in metres"),
        "MAX_POINTS_PER_VOXEL": integer(low=1),
        "MAX_NUMBER_OF_VOXELS": {"train": integer(low=1), "test": integer(low=1)},
    },
}
PROCESSOR_STEPS = named_entries("processor steps")


class DataProcessor:
    """``DATA_PROCESSOR``: the ordered list of mask / shuffle / voxelise steps, each checked
    against its table in :data:`STEP_KEYS` here, in the main process; ``where`` is the list's
    dotted key (with its file when the caller knows it) for the InputErrors."""

    def __init__(self, processor_cfg: Sequence[Mapping[str, Any]], point_cloud_range: np.ndarray,
                 training: bool, where: str = "DATA_PROCESSOR"):
        check_value(processor_cfg, PROCESSOR_STEPS, where)
        self.where = where
        self.steps: List[Mapping[str, Any]] = []
        self.point_cloud_range = np.asarray(point_cloud_range, dtype=np.float64)
        self.training = training
        self.voxel_size: Optional[np.ndarray] = None
        mode = "train" if training else "test"
        for i, entry in enumerate(processor_cfg):
            step_where = f"{where}[{i}]"
            if entry["NAME"] not in STEP_KEYS:
                raise InputError(f"{step_where}: unknown NAME={entry['NAME']!r}; known: "
                                 f"{sorted(STEP_KEYS)}")
            cfg = resolve_entry(entry, STEP_KEYS[entry["NAME"]], step_where)
            if cfg.NAME == "transform_points_to_voxels":
                self.voxel_size = np.asarray(cfg.VOXEL_SIZE, dtype=np.float64)
                if (self.grid_size < 1).any():
                    raise InputError(f"{step_where}.VOXEL_SIZE={list(cfg.VOXEL_SIZE)} leaves no "
                                     f"cell along an axis of the range "
                                     f"{self.point_cloud_range.tolist()}")
                self.max_points = cfg.MAX_POINTS_PER_VOXEL
                self.max_voxels = cfg.MAX_NUMBER_OF_VOXELS[mode]
            self.steps.append(cfg)

    @property
    def grid_size(self) -> np.ndarray:
        if self.voxel_size is None:
            raise InputError(f"{self.where} has no transform_points_to_voxels step: no grid")
        extent = self.point_cloud_range[3:] - self.point_cloud_range[:3]
        return np.round(extent / self.voxel_size).astype(np.int64)

    def __call__(self, sample: Dict[str, Any], rng: np.random.Generator) -> Dict[str, Any]:
        """Run the steps on ``sample`` in place (``gt_boxes`` optional) and return it."""
        mode = "train" if self.training else "test"
        for cfg in self.steps:
            name = cfg["NAME"]
            if name == "mask_points_and_boxes_outside_range":
                take_points(sample, np.flatnonzero(points_in_range(sample["points"],
                                                                   self.point_cloud_range)))
                if "gt_boxes" in sample and cfg.REMOVE_OUTSIDE_BOXES and self.training:
                    keep = boxes_in_range(sample["gt_boxes"], self.point_cloud_range)
                    for key in ("gt_boxes", "gt_names"):
                        if key in sample:
                            sample[key] = sample[key][keep]
            elif name == "shuffle_points":
                if cfg.SHUFFLE_ENABLED[mode]:
                    take_points(sample, rng.permutation(len(sample["points"])))
            else:
                voxels, coords, num_points = points_to_voxels(
                    sample["points"], self.voxel_size, self.point_cloud_range, self.max_points,
                    self.max_voxels)
                sample.update(voxels=voxels, voxel_coords=coords, voxel_num_points=num_points)
        return sample
