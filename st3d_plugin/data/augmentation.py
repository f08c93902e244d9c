"""Training augmentations with a replayable record (numpy only, runs in loader workers).

Each op draws its parameters from the sample's own generator and appends one plain-typed entry to
an :class:`AugmentationRecord`. Replaying the record on another scan of the same frame (its pseudo
low-beam version, a subset of its points) moves every point exactly as the full scan's
corresponding point moved: world ops are point-wise, and object ops act by membership in the boxes
as they were at that step, which is a property of each point alone.

gt_sampling (data/gt_sampling.py) is not run here: the dataset runs it on the raw scan, before the
camera crop, and its record entry (the pasted objects) replays as nothing, since a scan made from
the composed raw scan holds the pasted points already.

The magnitudes of the four ST3D curriculum ops (world rotation and scaling, object rotation and
scaling) are multiplied by an ``intensity`` given per call, so a curriculum can change them between
epochs without rebuilding anything (ST3D's ``re_prepare(intensity=...)``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from st3d_plugin.config import KeyTable, resolve_keys
from st3d_plugin.data.config_checks import (integer, interval, named_entries, names, number,
                                            numbers_list, resolve_entry)
from st3d_plugin.errors import InputError
from st3d_plugin.ops.box_np import boxes_to_corners_np, points_in_boxes_np

Entry = Dict[str, Any]


# ---- geometry shared by the ops and their replay -------------------------------------------

def _rotate_xy(xyz: np.ndarray, angle) -> np.ndarray:
    """Rotate (N, 3) about z, counter-clockwise, by one angle or one angle per row."""
    cos, sin = np.cos(angle), np.sin(angle)
    return np.column_stack([xyz[:, 0] * cos - xyz[:, 1] * sin, xyz[:, 0] * sin + xyz[:, 1] * cos,
                            xyz[:, 2]])


def flip_points(points: np.ndarray, axis: str) -> np.ndarray:
    """Mirror along the x axis (y -> -y) or the y axis (x -> -x)."""
    out = points.copy()
    out[:, 1 if axis == "x" else 0] *= -1
    return out


def flip_boxes(boxes: np.ndarray, axis: str) -> np.ndarray:
    out = boxes.copy()
    if axis == "x":
        out[:, 1] *= -1
        out[:, 6] = -out[:, 6]
    else:
        out[:, 0] *= -1
        out[:, 6] = -(out[:, 6] + np.pi)
    return out


def rotate_points(points: np.ndarray, angle: float) -> np.ndarray:
    """Rotate about the LiDAR z axis, counter-clockwise."""
    out = points.copy()
    out[:, :3] = _rotate_xy(points[:, :3], angle)
    return out


def rotate_boxes(boxes: np.ndarray, angle: float) -> np.ndarray:
    out = rotate_points(boxes, angle)
    out[:, 6] += angle
    return out


def scale_points(points: np.ndarray, scale: float) -> np.ndarray:
    out = points.copy()
    out[:, :3] *= scale
    return out


def scale_boxes(boxes: np.ndarray, scale: float) -> np.ndarray:
    out = boxes.copy()
    out[:, :6] *= scale
    return out


def transform_objects(points: np.ndarray, old_boxes: np.ndarray, new_boxes: np.ndarray
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """Carry each object's points from its old box to its new box, then drop the points the new
    boxes now cover that were not the object's own (ST3D's background removal).

    A point's pose in its old box frame is kept, with each axis stretched by the ratio of the new to
    the old dimensions, so one rule serves object rotation, uniform scaling and per-axis size
    normalisation. A point inside several old boxes belongs to the first. Returns the new points and
    the indices of the input rows kept.
    """
    if len(old_boxes) == 0:
        return points.copy(), np.arange(len(points))
    inside_old = points_in_boxes_np(points[:, :3], old_boxes)  # (M, N)
    owned = inside_old.any(axis=0)
    owner = np.argmax(inside_old, axis=0)[owned]
    out = points.copy()
    old, new = old_boxes[owner], new_boxes[owner]
    local = _rotate_xy(points[owned, :3] - old[:, :3], -old[:, 6]) * (new[:, 3:6] / old[:, 3:6])
    out[owned, :3] = _rotate_xy(local, new[:, 6]) + new[:, :3]
    owner_of_row = np.full(len(points), -1)
    owner_of_row[owned] = owner
    inside_new = points_in_boxes_np(out[:, :3], new_boxes)
    intruder = (inside_new & (owner_of_row[None, :] != np.arange(len(new_boxes))[:, None])).any(0)
    kept = np.flatnonzero(~intruder)
    return out[kept], kept


def bev_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, N) bool: box a[t] and box b[n] overlap in bird's-eye view (BEV IoU > 0), by the
    separating-axis test on their rectangles; boxes that only touch do not overlap."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), dtype=bool)
    corners_a = boxes_to_corners_np(a)[:, :4, :2]
    corners_b = boxes_to_corners_np(b)[:, :4, :2]

    def axes(boxes: np.ndarray) -> np.ndarray:  # (K, 2, 2) unit normals of the rectangle's edges
        cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        return np.stack([np.stack([cos, sin], -1), np.stack([-sin, cos], -1)], axis=1)

    shape = (len(a), len(b), 2, 2)
    all_axes = np.concatenate([np.broadcast_to(axes(a)[:, None], shape),
                               np.broadcast_to(axes(b)[None], shape)], axis=2)  # (T, N, 4, 2)
    proj_a = np.einsum("tnad,tkd->tnak", all_axes, corners_a)
    proj_b = np.einsum("tnad,nkd->tnak", all_axes, corners_b)
    separated = (proj_a.max(-1) <= proj_b.min(-1)) | (proj_b.max(-1) <= proj_a.min(-1))
    return ~separated.any(axis=-1)


# ---- the record ----------------------------------------------------------------------------

@dataclass
class AugmentationRecord:
    """What was applied to one sample, in order, as plain types (lists, floats, strings)."""

    entries: List[Entry] = field(default_factory=list)

    def to_list(self) -> List[Entry]:
        return [dict(entry) for entry in self.entries]

    @classmethod
    def from_list(cls, entries: Sequence[Mapping[str, Any]]) -> "AugmentationRecord":
        for entry in entries:
            if entry.get("op") not in _REPLAY:
                raise InputError(f"augmentation record: unknown op {entry.get('op')!r}; known: "
                                 f"{sorted(_REPLAY)}")
        return cls([dict(entry) for entry in entries])

    def replay_indexed(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Apply the recorded geometry to another scan of the frame; also return the indices of
        its rows that survive (object ops drop background points that a moved object now covers),
        so per-point sidecars such as ring labels stay aligned."""
        kept = np.arange(len(points))
        for entry in self.entries:
            points, index = _REPLAY[entry["op"]](points, entry)
            kept = kept[index]
        return points, kept

    def replay(self, points: np.ndarray) -> np.ndarray:
        return self.replay_indexed(points)[0]


def _all_rows(points: np.ndarray) -> np.ndarray:
    return np.arange(len(points))


def _replay_objects(points: np.ndarray, entry: Entry) -> Tuple[np.ndarray, np.ndarray]:
    old = np.asarray(entry["old_boxes"], dtype=np.float64).reshape(-1, 7)
    new = np.asarray(entry["new_boxes"], dtype=np.float64).reshape(-1, 7)
    return transform_objects(points, old, new)


_REPLAY: Dict[str, Callable[[np.ndarray, Entry], Tuple[np.ndarray, np.ndarray]]] = {
    # the paste of database objects happened on the raw scan, before the camera crop and any
    # pseudo low-beam thinning: a scan made from that composed raw scan holds them already
    "gt_sampling": lambda p, e: (p, _all_rows(p)),
    "world_flip": lambda p, e: (flip_points(p, e["axis"]), _all_rows(p)),
    "world_rotation": lambda p, e: (rotate_points(p, e["angle"]), _all_rows(p)),
    "world_scaling": lambda p, e: (scale_points(p, e["scale"]), _all_rows(p)),
    "object_transform": _replay_objects,
}


# ---- the ops -------------------------------------------------------------------------------

@dataclass
class AugState:
    """One sample going through the ops; ``movable`` marks the boxes object ops may touch (the
    selected classes, as OpenPCDet's gt_boxes_mask); ``kept`` maps rows to the input scan."""

    points: np.ndarray
    boxes: np.ndarray
    movable: np.ndarray
    kept: np.ndarray
    record: AugmentationRecord


def _range(cfg: Mapping[str, Any], key: str, neutral: float, intensity: float
           ) -> Tuple[float, float]:
    """The configured [low, high] (a scalar v means [-v, v]), stretched about ``neutral``."""
    value = cfg[key]
    low, high = (-value, value) if np.isscalar(value) else value
    return neutral + (low - neutral) * intensity, neutral + (high - neutral) * intensity


def _world_flip(state: AugState, cfg: Mapping[str, Any], rng: np.random.Generator,
                intensity: float) -> None:
    for axis in cfg["ALONG_AXIS_LIST"]:
        if rng.random() < 0.5:
            state.points = flip_points(state.points, axis)
            state.boxes = flip_boxes(state.boxes, axis)
            state.record.entries.append({"op": "world_flip", "axis": str(axis)})


def _world_rotation(state: AugState, cfg: Mapping[str, Any], rng: np.random.Generator,
                    intensity: float) -> None:
    angle = float(rng.uniform(*_range(cfg, "WORLD_ROT_ANGLE", 0.0, intensity)))
    state.points = rotate_points(state.points, angle)
    state.boxes = rotate_boxes(state.boxes, angle)
    state.record.entries.append({"op": "world_rotation", "angle": angle})


def _world_scaling(state: AugState, cfg: Mapping[str, Any], rng: np.random.Generator,
                   intensity: float) -> None:
    low, high = _range(cfg, "WORLD_SCALE_RANGE", 1.0, intensity)
    if high - low < 1e-3:  # OpenPCDet: a degenerate range means "off"
        return
    scale = float(rng.uniform(low, high))
    state.points = scale_points(state.points, scale)
    state.boxes = scale_boxes(state.boxes, scale)
    state.record.entries.append({"op": "world_scaling", "scale": scale})


def _place_objects(state: AugState, candidates: np.ndarray, chosen: np.ndarray, name: str) -> None:
    """Give each chosen box the first of its candidate poses (K tries, (M, K, 7)) that overlaps no
    other box in BEV, box by box against the boxes as already moved (ST3D), then move the points."""
    boxes = state.boxes[:, :7].copy()
    moved = []
    for k in np.flatnonzero(chosen):
        others = np.delete(boxes, k, axis=0)
        free = ~bev_overlap(candidates[k], others).any(axis=1)
        if free.any():
            boxes[k] = candidates[k][np.argmax(free)]
            moved.append(k)
    _move_objects(state, np.asarray(moved, dtype=np.int64), boxes[moved], name)


def _move_objects(state: AugState, moved: np.ndarray, new: np.ndarray, name: str) -> None:
    """Give boxes ``moved`` the poses ``new`` (K, 7), carry their points, record the step."""
    if len(moved) == 0:
        return
    old = state.boxes[moved, :7]
    state.points, index = transform_objects(state.points, old, new)
    state.kept = state.kept[index]
    state.boxes = state.boxes.copy()
    state.boxes[moved, :7] = new
    state.record.entries.append({"op": "object_transform", "name": name,
                                 "old_boxes": old.tolist(), "new_boxes": new.tolist()})


def _object_scaling(state: AugState, cfg: Mapping[str, Any], rng: np.random.Generator,
                    intensity: float) -> None:
    tries = cfg["NUM_TRY"]
    scales = rng.uniform(*_range(cfg, "SCALE_UNIFORM_NOISE", 1.0, intensity),
                         size=(len(state.boxes), tries))
    candidates = np.repeat(state.boxes[:, None, :7], tries, axis=1)
    candidates[..., 3:6] *= scales[..., None]
    candidates[..., 2] += (candidates[..., 5] - state.boxes[:, None, 5]) / 2  # keep the bottom
    _place_objects(state, candidates, state.movable, "random_object_scaling")


def _object_rotation(state: AugState, cfg: Mapping[str, Any], rng: np.random.Generator,
                     intensity: float) -> None:
    tries = cfg["NUM_TRY"]
    chosen = rng.random(len(state.boxes)) < cfg["ROT_PROB"]
    noise = rng.uniform(*_range(cfg, "ROT_UNIFORM_NOISE", 0.0, intensity),
                        size=(len(state.boxes), tries))
    candidates = np.repeat(state.boxes[:, None, :7], tries, axis=1)
    candidates[..., 6] += noise
    _place_objects(state, candidates, chosen & state.movable, "random_object_rotation")


def _normalize_object_size(state: AugState, cfg: Mapping[str, Any], rng: np.random.Generator,
                           intensity: float) -> None:
    """ST3D's statistical normalisation (SN): each movable box grows by SIZE_RES (dl, dw, dh)
    with its bottom kept (centre z + dh / 2); its points stretch about the box centre by
    (lwh + SIZE_RES) / lwh and background points the enlarged box now covers are dropped. A box
    the residual would make empty keeps its size. Deterministic: not a curriculum op."""
    size_res = np.asarray(cfg["SIZE_RES"], dtype=np.float64)
    new = state.boxes[:, :7].copy()
    new[:, 3:6] += size_res
    new[:, 2] += size_res[2] / 2
    chosen = np.flatnonzero(state.movable & (new[:, 3:6] > 0).all(axis=1))
    _move_objects(state, chosen, new[chosen], "normalize_object_size")


@dataclass(frozen=True)
class OpSpec:
    func: Callable[[AugState, Mapping[str, Any], np.random.Generator, float], None]
    keys: KeyTable  # the op's keys, types and ranges; the op sees them with defaults filled in


# radians: a bound that a range written in degrees by mistake (45, 180) does not pass
_ANGLE = {"low": -2 * np.pi, "high": 2 * np.pi, "note": "(radians)"}
_NUM_TRY = integer(50, low=1, note="(candidate poses per box)")

OPS: Dict[str, OpSpec] = {
    "random_world_flip": OpSpec(_world_flip, {
        "ALONG_AXIS_LIST": names(choices=("x", "y"), what="axes")}),
    "random_world_rotation": OpSpec(_world_rotation, {
        "WORLD_ROT_ANGLE": interval(symmetric=True, **_ANGLE)}),
    "random_world_scaling": OpSpec(_world_scaling, {
        "WORLD_SCALE_RANGE": interval(low=0, low_open=True)}),
    "random_object_scaling": OpSpec(_object_scaling, {
        "SCALE_UNIFORM_NOISE": interval(low=0, low_open=True), "NUM_TRY": _NUM_TRY}),
    "random_object_rotation": OpSpec(_object_rotation, {
        "ROT_UNIFORM_NOISE": interval(symmetric=True, **_ANGLE),
        "ROT_PROB": number(low=0, high=1), "NUM_TRY": _NUM_TRY}),
    "normalize_object_size": OpSpec(_normalize_object_size, {
        "SIZE_RES": numbers_list(3, note="[dl, dw, dh] in metres")}),
}


# ops the dataset runs on the frame's raw scan, before the camera crop (data/gt_sampling.py):
# the augmentor only hands them on, checked for their place in the list
SCENE_OPS = ("gt_sampling",)

AUGMENTOR_KEYS: KeyTable = {
    "AUG_CONFIG_LIST": named_entries("augmentation ops"),
    "DISABLE_AUG_LIST": names((), what="op names"),
}


class DataAugmentor:
    """The configured op queue (``DATA_AUGMENTOR``: AUG_CONFIG_LIST, DISABLE_AUG_LIST), every
    op's keys checked against its table in :data:`OPS` here, in the main process.

    ``scene_ops`` holds the enabled :data:`SCENE_OPS` entries as (where, cfg) for the dataset; a
    disabled one is not checked, as OpenPCDet skips it (ST3D's target configs disable a
    gt_sampling whose database belongs to the source). ``where`` is the block's dotted key (with
    its file when the caller knows it) for the InputErrors."""

    def __init__(self, augmentor_cfg: Optional[Mapping[str, Any]],
                 where: str = "DATA_AUGMENTOR"):
        block = resolve_keys(augmentor_cfg, AUGMENTOR_KEYS, where)
        disabled = set(block.DISABLE_AUG_LIST)
        self.ops: List[Mapping[str, Any]] = []
        self.scene_ops: List[Tuple[str, Mapping[str, Any]]] = []
        for i, cfg in enumerate(block.AUG_CONFIG_LIST):
            entry_where = f"{where}.AUG_CONFIG_LIST[{i}]"
            name = cfg["NAME"]
            if name in SCENE_OPS:
                if i != 0:
                    raise InputError(f"{entry_where}: {name} should come first in "
                                     f"AUG_CONFIG_LIST: it pastes objects into the raw scan, "
                                     f"before the camera crop and every other op")
                if name not in disabled:
                    self.scene_ops.append((entry_where, cfg))
                continue
            if name not in OPS:
                raise InputError(f"{entry_where}: unknown augmentation NAME={name!r}; known: "
                                 f"{sorted(set(OPS) | set(SCENE_OPS))}")
            op_cfg = resolve_entry(cfg, OPS[name].keys, entry_where)
            if name not in disabled:
                self.ops.append(op_cfg)

    def __call__(self, points: np.ndarray, boxes: np.ndarray, movable: np.ndarray,
                 rng: np.random.Generator, intensity: float = 1.0) -> AugState:
        """Augment one sample; ``boxes`` (M, >=7) keep their extra columns untouched."""
        state = AugState(points, np.asarray(boxes, dtype=np.float64), np.asarray(movable, bool),
                         np.arange(len(points)), AugmentationRecord())
        for cfg in self.ops:
            OPS[cfg["NAME"]].func(state, cfg, rng, intensity)
        return state
