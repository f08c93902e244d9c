"""OpenPCDet's ``gt_sampling`` (its DataBaseSampler): paste objects of other frames, from the
database ``st3d-ld database`` builds, into a training frame's RAW scan (numpy only).

The paste happens before the camera crop and before any pseudo low-beam thinning, so the
middle-domain wrapper thins the composed scan and each pasted object keeps exactly its points on
the kept lasers (its ring labels come from the database). The other ops then run on the
composed frame as on any frame; the pasted objects are ordinary, movable boxes of their class.

Semantics as OpenPCDet's ``database_sampler.py``: PREPARE filters the database per class;
SAMPLE_GROUPS gives the objects per class a frame should reach (with LIMIT_WHOLE_SCENE its own
objects of the class count); objects are drawn without replacement from a shuffled class list;
a drawn box that overlaps (BEV) a box of the frame, an object pasted for an earlier class, or
another drawn box is dropped; the scene points inside the kept boxes (enlarged by
REMOVE_EXTRA_WIDTH) are removed and the objects' points are added at their original LiDAR pose.
Unlike OpenPCDet, the draw comes from the sample's generator (seed, epoch, index), so a sample is
reproducible, and no pointer into the shuffled list is carried from one frame to the next.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from st3d_plugin.config import REQUIRED, KeyTable, resolve_keys
from st3d_plugin.data.augmentation import bev_overlap
from st3d_plugin.data.config_checks import (flag, integer, is_int, is_list, names,
                                            numbers_list, resolve_entry)
from st3d_plugin.data.gt_database import GtDatabase, load_database
from st3d_plugin.errors import InputError
from st3d_plugin.ops.box_np import points_in_boxes_np

PathLike = Union[str, os.PathLike]


# ---- configuration --------------------------------------------------------------------------

def _is_class_counts(values: Any) -> bool:
    """['Car:15', ...]: a class name, a colon, a count >= 0."""
    def one(value: Any) -> bool:
        name, sep, count = value.partition(":") if isinstance(value, str) else ("", "", "")
        return bool(sep and name.strip() and count.strip().isdigit())
    return is_list(values) and all(map(one, values))


def _class_counts(values: Sequence[str]) -> Tuple[Tuple[str, int], ...]:
    """['Car:15', ...] -> (('Car', 15), ...), for values :func:`_is_class_counts` passed."""
    return tuple((name.strip(), int(count)) for name, _, count in
                 (value.partition(":") for value in values))


_CLASS_COUNTS = "a list of 'Class:N' strings with N >= 0 (e.g. 'Car:15')"
DIFFICULTIES = (-1, 0, 1, 2)

# the entry's keys, types and ranges (OpenPCDet's names); what is not supported is refused here
GT_SAMPLING_KEYS: KeyTable = {
    "DB_INFO_PATH": names(nonempty=True, what="database info files "
                                               "(e.g. [gt_database/dbinfos_train.json])"),
    "PREPARE": (REQUIRED, lambda v: isinstance(v, Mapping), "a mapping of PREPARE filters"),
    "SAMPLE_GROUPS": (REQUIRED, _is_class_counts, _CLASS_COUNTS),
    "NUM_POINT_FEATURES": integer(low=3),
    "REMOVE_EXTRA_WIDTH": numbers_list(3, low=0, note="[dx, dy, dz] in metres"),
    "LIMIT_WHOLE_SCENE": flag(False),
    "USE_ROAD_PLANE": (False, lambda v: v is False,
                       "False: KITTI-layout roots here carry no road planes"),
    "DATABASE_WITH_FAKELIDAR": (False, lambda v: v is False,
                                "False: st3d-ld database stores LiDAR boxes, never fake-lidar "
                                "ones"),
}
PREPARE_KEYS: KeyTable = {  # OpenPCDet's filters; N = 0 keeps the class unfiltered
    "filter_by_min_points": ((), _is_class_counts, _CLASS_COUNTS),
    "filter_by_difficulty": ((), lambda v: is_list(v) and all(is_int(d) and d in DIFFICULTIES
                                                              for d in v),
                             f"a list of difficulties to drop among {list(DIFFICULTIES)}"),
}


@dataclass(frozen=True)
class GtSamplingConfig:
    db_info_paths: Tuple[str, ...]
    min_points: Tuple[Tuple[str, int], ...]  # PREPARE.filter_by_min_points
    drop_difficulties: Tuple[int, ...]  # PREPARE.filter_by_difficulty
    sample_groups: Tuple[Tuple[str, int], ...]
    num_point_features: int
    remove_extra_width: Tuple[float, float, float]
    limit_whole_scene: bool


def parse_config(cfg: Mapping[str, Any], where: str) -> GtSamplingConfig:
    """A gt_sampling entry of AUG_CONFIG_LIST checked against :data:`GT_SAMPLING_KEYS` (its
    PREPARE against :data:`PREPARE_KEYS`); ``where`` is the entry's dotted key."""
    keys = resolve_entry(cfg, GT_SAMPLING_KEYS, where)
    prepare = resolve_keys(keys.PREPARE, PREPARE_KEYS, f"{where}.PREPARE")
    return GtSamplingConfig(tuple(keys.DB_INFO_PATH), _class_counts(prepare.filter_by_min_points),
                            tuple(int(d) for d in prepare.filter_by_difficulty),
                            _class_counts(keys.SAMPLE_GROUPS), int(keys.NUM_POINT_FEATURES),
                            tuple(float(v) for v in keys.REMOVE_EXTRA_WIDTH),
                            keys.LIMIT_WHOLE_SCENE)


# ---- the database as per-class arrays -------------------------------------------------------

@dataclass
class ClassPool:
    """One class's database objects after PREPARE: boxes (K, 7), point rows, provenance."""

    boxes: np.ndarray
    offsets: np.ndarray  # into the sampler's concatenated points
    counts: np.ndarray
    difficulty: np.ndarray
    frame_ids: List[str]
    gt_idx: List[int]

    def __len__(self) -> int:
        return len(self.counts)

    def take(self, keep: np.ndarray) -> "ClassPool":
        return ClassPool(self.boxes[keep], self.offsets[keep], self.counts[keep],
                         self.difficulty[keep], [self.frame_ids[i] for i in np.flatnonzero(keep)],
                         [self.gt_idx[i] for i in np.flatnonzero(keep)])


def _pool(entries: Sequence[Mapping[str, Any]], base: int) -> ClassPool:
    return ClassPool(np.array([e["box3d_lidar"] for e in entries], dtype=np.float64).reshape(-1, 7),
                     np.array([e["point_offset"] for e in entries], dtype=np.int64) + base,
                     np.array([e["num_points_in_gt"] for e in entries], dtype=np.int64),
                     np.array([e["difficulty"] for e in entries], dtype=np.int64),
                     [str(e["frame_id"]) for e in entries], [int(e["gt_idx"]) for e in entries])


def _concat_pools(pools: Sequence[ClassPool]) -> ClassPool:
    return ClassPool(np.concatenate([p.boxes for p in pools]).reshape(-1, 7),
                     np.concatenate([p.offsets for p in pools]),
                     np.concatenate([p.counts for p in pools]),
                     np.concatenate([p.difficulty for p in pools]),
                     [f for p in pools for f in p.frame_ids], [g for p in pools for g in p.gt_idx])


def _prepare(pools: Dict[str, ClassPool], config: GtSamplingConfig) -> Dict[str, ClassPool]:
    """OpenPCDet's PREPARE: min points per class (N = 0: no filter), difficulties to drop."""
    for class_name, minimum in config.min_points:
        if minimum > 0 and class_name in pools:
            pools[class_name] = pools[class_name].take(pools[class_name].counts >= minimum)
    if config.drop_difficulties:
        pools = {k: p.take(~np.isin(p.difficulty, config.drop_difficulties))
                 for k, p in pools.items()}
    return pools


# ---- the op ---------------------------------------------------------------------------------

@dataclass
class Paste:
    """A frame after gt_sampling, and the record entry that lists the pasted objects."""

    points: np.ndarray  # the objects' points first, then the scene's points left
    ring: Optional[np.ndarray]
    boxes: np.ndarray  # the frame's boxes, then the pasted ones
    class_ids: np.ndarray
    entry: Dict[str, Any]
    num_drawn: int  # objects drawn before the collision test


class GtSampler:
    """The configured database, filtered, ready to paste into raw scans."""

    def __init__(self, config: GtSamplingConfig, root: PathLike, class_names: Sequence[str],
                 where: str = "gt_sampling"):
        self.config = config
        self.class_names = list(class_names)
        pools: Dict[str, List[ClassPool]] = {}
        points, rings = [], []
        base = 0
        databases: List[GtDatabase] = []
        for rel in config.db_info_paths:
            path = Path(root) / rel
            if not path.is_file():
                raise InputError(f"{where}: DB_INFO_PATH {path} does not exist; build it with "
                                 f"st3d-ld database {root}")
            database = load_database(path)
            database.check_current(root)
            if database.points.shape[1] != config.num_point_features:
                raise InputError(f"{where}: NUM_POINT_FEATURES={config.num_point_features}, but "
                                 f"{path} holds points with {database.points.shape[1]} columns")
            databases.append(database)
            for name, entries in database.infos.items():
                pools.setdefault(name, []).append(_pool(entries, base))
            points.append(database.points)
            rings.append(database.ring)
            base += len(database.points)
        self.points = points[0] if len(points) == 1 else np.concatenate(points)
        self.ring = None if any(r is None for r in rings) else (
            rings[0] if len(rings) == 1 else np.concatenate(rings))
        self.db_paths = [str(d.path) for d in databases]
        merged = {name: _concat_pools(p) for name, p in pools.items()}
        for name, _ in config.sample_groups:
            built_for = [d.manifest.get("classes") for d in databases]
            if name in self.class_names and name not in merged and \
                    any(c is not None and name not in c for c in built_for):
                raise InputError(f"{where}: SAMPLE_GROUPS samples {name!r}, but the database "
                                 f"was built for classes {built_for}; rebuild with st3d-ld "
                                 f"database {root} --classes ... {name}")
        self.pools = _prepare(merged, config)
        # classes not trained on are skipped, as OpenPCDet does
        self.groups = [(self.class_names.index(name) + 1, name, count)
                       for name, count in config.sample_groups if name in self.class_names]

    def _describe(self, name: str, row: int) -> Dict[str, Any]:
        pool = self.pools[name]
        return {"name": name, "frame_id": pool.frame_ids[row], "gt_idx": pool.gt_idx[row],
                "box3d_lidar": pool.boxes[row].tolist(), "num_points": int(pool.counts[row])}

    def __call__(self, frame_id: str, points: np.ndarray, ring: Optional[np.ndarray],
                 boxes: np.ndarray, class_ids: np.ndarray, rng: np.random.Generator
                 ) -> Optional[Paste]:
        """Paste into one raw frame; None when nothing was pasted (the frame stays as it is)."""
        existing = np.asarray(boxes, dtype=np.float64)[:, :7]
        chosen: List[Tuple[str, np.ndarray, int]] = []  # (class, pool rows, class id)
        drawn = 0
        for class_id, name, target in self.groups:
            pool = self.pools.get(name)
            wanted = target - int(np.count_nonzero(class_ids == class_id)) \
                if self.config.limit_whole_scene else target
            if pool is None or wanted <= 0 or len(pool) == 0:
                continue
            pick = rng.choice(len(pool), size=min(wanted, len(pool)), replace=False)
            drawn += len(pick)
            candidates = pool.boxes[pick]
            mutual = bev_overlap(candidates, candidates)
            np.fill_diagonal(mutual, False)
            free = ~(bev_overlap(candidates, existing).any(axis=1) | mutual.any(axis=1))
            if free.any():
                chosen.append((name, pick[free], class_id))
                existing = np.vstack([existing, candidates[free]])
        if not chosen:
            return None
        if points.shape[1] != self.points.shape[1]:
            raise InputError(f"frame {frame_id}: its scan has {points.shape[1]} columns, the "
                             f"database {self.db_paths} {self.points.shape[1]}")
        if ring is not None and self.ring is None:
            raise InputError(f"frame {frame_id} has ring labels but the database "
                             f"{self.db_paths} has none, so the pasted points would have no "
                             f"laser; rebuild it with st3d-ld database on a root with rings")
        new_boxes = np.concatenate([self.pools[n].boxes[rows] for n, rows, _ in chosen])
        offsets = np.concatenate([self.pools[n].offsets[rows] for n, rows, _ in chosen])
        counts = np.concatenate([self.pools[n].counts[rows] for n, rows, _ in chosen])
        starts = np.cumsum(counts) - counts
        point_rows = np.repeat(offsets - starts, counts) + np.arange(counts.sum())
        objects = self.points[point_rows]
        objects[:, :3] = (objects[:, :3] + np.repeat(new_boxes[:, :3], counts, axis=0)
                          ).astype(np.float32)
        enlarged = new_boxes.copy()
        enlarged[:, 3:6] += np.asarray(self.config.remove_extra_width)
        scene = np.flatnonzero(~points_in_boxes_np(points[:, :3], enlarged).any(axis=0))
        out_ring = None if ring is None else np.concatenate(
            [self.ring[point_rows].astype(ring.dtype), ring[scene]])
        entry = {"op": "gt_sampling", "objects": [self._describe(n, r) for n, rows, _ in chosen
                                                  for r in rows.tolist()],
                 "removed_points": int(len(points) - len(scene))}
        new_ids = np.concatenate([np.full(len(rows), cid, dtype=np.float32)
                                  for _, rows, cid in chosen])
        return Paste(np.concatenate([objects, points[scene]]).astype(np.float32), out_ring,
                     np.vstack([np.asarray(boxes, dtype=np.float64), new_boxes]),
                     np.concatenate([np.asarray(class_ids, dtype=np.float32), new_ids]),
                     entry, drawn)
