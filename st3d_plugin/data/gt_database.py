"""OpenPCDet's ground-truth database of a KITTI-layout root, in a format read without pickle
(numpy only).

``st3d-ld database ROOT --split S`` writes, under ROOT/gt_database/:

- ``points_S.npy``: float32 (P, C), every object's points from the frame's FULL raw scan (not
  its camera crop), x, y, z relative to the box centre, as OpenPCDet stores them;
- ``ring_S.npy``: uint8 (P,), each of those points' laser, when the root has ring sidecars;
- ``dbinfos_S.json``, written last: ``infos`` (class -> one entry per object, OpenPCDet's keys:
  name, frame_id, gt_idx (its row in the label file), box3d_lidar, num_points_in_gt, difficulty,
  bbox, and point_offset: its points are rows point_offset .. point_offset + num_points_in_gt of
  the points file) and ``manifest`` (the split's frame ids, a digest of their label files, the
  classes kept, each array file's shape and sha256).

A database whose split or labels changed, or whose array files do not match the manifest, is an
InputError that says to rebuild it; rebuilding an up-to-date database writes nothing.
"""
from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from st3d_plugin.beams.pointio import read_points
from st3d_plugin.data.kitti_files import frame_file, label_objects, read_ring, read_split
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_bytes, atomic_write_text
from st3d_plugin.formats.kitti import difficulty_levels, read_calib, read_label
from st3d_plugin.ops.box_np import points_in_boxes_np

PathLike = Union[str, os.PathLike]
Entry = Dict[str, Any]

DATABASE_DIR = "gt_database"
FORMAT = "st3d_plugin gt_database"
VERSION = 1
# what decides whether a stored database is the one a build would write
BUILD_KEYS = ("format", "version", "split", "frame_ids", "labels_sha256", "classes", "with_ring")


@dataclass(frozen=True)
class DatabaseFiles:
    info: Path
    points: Path
    ring: Path


def database_files(root: PathLike, split: str) -> DatabaseFiles:
    folder = Path(root) / DATABASE_DIR
    return DatabaseFiles(folder / f"dbinfos_{split}.json", folder / f"points_{split}.npy",
                         folder / f"ring_{split}.npy")


def rebuild_hint(root: PathLike, split: str) -> str:
    return f"rebuild with st3d-ld database {root} --split {split}"


def labels_sha256(root: PathLike, frame_ids: Sequence[str]) -> str:
    """One digest of the split's label files, so an edited label shows as a stale database."""
    digest = hashlib.sha256()
    for frame_id in frame_ids:
        path = frame_file(root, "label_2", frame_id, ".txt")
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InputError(f"{path}: cannot read label file ({exc.strerror})") from exc
        digest.update(f"{frame_id}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def _ring_presence(root: PathLike, frame_ids: Sequence[str]) -> bool:
    """Whether the split has ring sidecars; a split with some but not all is refused, as a
    database with rings for some objects only could not serve the pseudo scans."""
    has = [frame_file(root, "ring", frame_id, ".npy").is_file() for frame_id in frame_ids]
    if any(has) and not all(has):
        missing = frame_ids[has.index(False)]
        raise InputError(f"{frame_file(root, 'ring', missing, '.npy')}: missing, while other "
                         f"frames of the split have ring sidecars; give every frame one or none")
    return bool(has) and all(has)


def build_manifest(root: PathLike, split: str, classes: Optional[Sequence[str]]) -> Dict[str, Any]:
    """The BUILD_KEYS part of the manifest a build of ``split`` would write now."""
    frame_ids = read_split(root, split)
    if not frame_ids:
        raise InputError(f"{Path(root) / 'ImageSets' / f'{split}.txt'}: the split lists no frames")
    return {"format": FORMAT, "version": VERSION, "split": split, "frame_ids": frame_ids,
            "labels_sha256": labels_sha256(root, frame_ids),
            "classes": None if classes is None else sorted(set(classes)),
            "with_ring": _ring_presence(root, frame_ids)}


# ---- building -------------------------------------------------------------------------------

def frame_objects(root: PathLike, frame_id: str, classes: Optional[Sequence[str]],
                  with_ring: bool) -> Tuple[List[Entry], np.ndarray, Optional[np.ndarray]]:
    """One frame's database entries (point_offset relative to the frame) and its objects'
    points relative to their box centres, object after object, with their ring labels."""
    points = read_points(frame_file(root, "velodyne", frame_id, ".bin"))
    ring = None
    if with_ring:
        ring = read_ring(frame_file(root, "ring", frame_id, ".npy"), len(points))
    annos = read_label(frame_file(root, "label_2", frame_id, ".txt"))
    rows, boxes = label_objects(annos, read_calib(frame_file(root, "calib", frame_id, ".txt")))
    if classes is not None:
        wanted = np.isin(annos["name"][rows], list(classes))
        rows, boxes = rows[wanted], boxes[wanted]
    inside = points_in_boxes_np(points[:, :3], boxes)  # (M, N)
    owner, index = np.nonzero(inside)  # object by object, each in scan order
    relative = points[index]
    relative[:, :3] = (points[index, :3].astype(np.float64) - boxes[owner, :3]).astype(np.float32)
    counts = inside.sum(axis=1)
    offsets = np.cumsum(counts) - counts
    level = difficulty_levels(annos)[rows]
    entries = [{"name": str(annos["name"][row]), "frame_id": frame_id, "gt_idx": int(row),
                "box3d_lidar": boxes[m].tolist(), "num_points_in_gt": int(counts[m]),
                "difficulty": int(level[m]), "bbox": annos["bbox"][row].tolist(),
                "point_offset": int(offsets[m])} for m, row in enumerate(rows)]
    return entries, relative, None if ring is None else ring[index].astype(np.uint8)


def _frame_objects_star(args: tuple) -> Tuple[List[Entry], np.ndarray, Optional[np.ndarray]]:
    return frame_objects(*args)


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _array_manifest(path: Path, data: bytes, array: np.ndarray) -> Dict[str, Any]:
    return {"file": path.name, "shape": list(array.shape), "dtype": str(array.dtype),
            "sha256": hashlib.sha256(data).hexdigest()}


@dataclass(frozen=True)
class BuildResult:
    info: Path
    written: bool
    counts: Dict[str, int]  # objects per class in the database


def build_database(root: PathLike, split: str = "train", classes: Optional[Sequence[str]] = None,
                   workers: int = 1, progress: bool = False) -> BuildResult:
    """Write ROOT/gt_database/*_split.* unless an up-to-date database is already there."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers={workers!r} should be a positive integer")
    files = database_files(root, split)
    wanted = build_manifest(root, split, classes)
    try:
        current = load_database(files.info)
    except InputError:
        current = None  # missing, stale format or corrupt: build it anew
    if current is not None and all(current.manifest.get(k) == wanted[k] for k in BUILD_KEYS):
        return BuildResult(files.info, False, current.counts())
    jobs = [(str(root), frame_id, wanted["classes"], wanted["with_ring"])
            for frame_id in wanted["frame_ids"]]
    from tqdm import tqdm  # the builder's alone: the dataset imports this module in workers

    bar = tqdm(total=len(jobs), desc=f"gt_database {split}", unit="frame", disable=not progress)
    parts = []
    try:
        if workers == 1 or len(jobs) == 1:
            for job in jobs:
                parts.append(frame_objects(*job))
                bar.update()
        else:
            with multiprocessing.get_context("fork").Pool(min(workers, len(jobs))) as pool:
                for part in pool.imap(_frame_objects_star, jobs):  # in order: a stable layout
                    parts.append(part)
                    bar.update()
    finally:
        bar.close()
    infos: Dict[str, List[Entry]] = {}
    offset = 0
    for entries, relative, _ in parts:
        for entry in entries:
            entry["point_offset"] += offset
            infos.setdefault(entry["name"], []).append(entry)
        offset += len(relative)
    points = np.concatenate([relative for _, relative, _ in parts]).astype(np.float32)
    manifest = dict(wanted)
    data = _npy_bytes(points)
    atomic_write_bytes(files.points, data)
    manifest["points"] = _array_manifest(files.points, data, points)
    manifest["ring"] = None
    if wanted["with_ring"]:
        ring = np.concatenate([part[2] for part in parts]).astype(np.uint8)
        data = _npy_bytes(ring)
        atomic_write_bytes(files.ring, data)
        manifest["ring"] = _array_manifest(files.ring, data, ring)
    else:
        files.ring.unlink(missing_ok=True)  # a stale one from a build with rings
    atomic_write_text(files.info, json.dumps({"manifest": manifest, "infos": infos}) + "\n")
    return BuildResult(files.info, True, {name: len(v) for name, v in sorted(infos.items())})


# ---- reading --------------------------------------------------------------------------------

@dataclass
class GtDatabase:
    """A loaded database: ``infos`` (class -> entries), ``points`` (P, C) float32 relative to
    each box centre, ``ring`` (P,) uint8 or None, and the build ``manifest``."""

    path: Path
    manifest: Dict[str, Any]
    infos: Dict[str, List[Entry]]
    points: np.ndarray
    ring: Optional[np.ndarray]

    def counts(self) -> Dict[str, int]:
        return {name: len(entries) for name, entries in sorted(self.infos.items())}

    def check_current(self, root: PathLike) -> None:
        """Refuse a database whose split's frame ids or label files changed since it was built."""
        split = self.manifest["split"]
        frame_ids = read_split(root, split)
        if frame_ids != self.manifest["frame_ids"]:
            raise InputError(f"{self.path}: built for another list of frames than "
                             f"{Path(root) / 'ImageSets' / f'{split}.txt'} holds now; "
                             f"{rebuild_hint(root, split)}")
        if labels_sha256(root, frame_ids) != self.manifest["labels_sha256"]:
            raise InputError(f"{self.path}: the label files of split {split!r} changed since the "
                             f"database was built; {rebuild_hint(root, split)}")


def _load_array(info: Path, described: Any, key: str, rebuild: str) -> np.ndarray:
    """An array file the manifest describes, checked against its digest, shape and dtype."""
    if not isinstance(described, Mapping) or not isinstance(described.get("file"), str):
        raise InputError(f"{info}: manifest.{key} should describe the {key} file; {rebuild}")
    path = info.parent / described["file"]
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror}); {rebuild}") from exc
    if hashlib.sha256(data).hexdigest() != described.get("sha256"):
        raise InputError(f"{path}: does not match {info.name} (truncated, corrupt or from "
                         f"another build); {rebuild}")
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a numpy array file ({exc}); {rebuild}") from exc
    if list(array.shape) != described.get("shape") or str(array.dtype) != described.get("dtype"):
        raise InputError(f"{path}: holds {array.dtype} {list(array.shape)}, {info.name} expects "
                         f"{described.get('dtype')} {described.get('shape')}; {rebuild}")
    return array


def _check_entries(info: Path, infos: Any, num_points: int, rebuild: str) -> None:
    if not isinstance(infos, Mapping) or not all(isinstance(v, list) for v in infos.values()):
        raise InputError(f"{info}: 'infos' should map class names to lists of objects; {rebuild}")
    keys = ("name", "frame_id", "gt_idx", "box3d_lidar", "num_points_in_gt", "difficulty",
            "point_offset")
    for name, entries in infos.items():
        for i, entry in enumerate(entries):
            missing = [k for k in keys if not isinstance(entry, Mapping) or k not in entry]
            if missing:
                raise InputError(f"{info}: infos[{name!r}][{i}] lacks {missing}; {rebuild}")
            start, count = entry["point_offset"], entry["num_points_in_gt"]
            if not (isinstance(start, int) and isinstance(count, int) and 0 <= start
                    and count >= 0 and start + count <= num_points
                    and np.shape(entry["box3d_lidar"]) == (7,)):
                raise InputError(f"{info}: infos[{name!r}][{i}] has a bad box or point range "
                                 f"{start}+{count} (the points file has {num_points} rows); "
                                 f"{rebuild}")


def load_database(info_path: PathLike) -> GtDatabase:
    """Read a database with json and ``np.load(allow_pickle=False)`` only; every file is checked
    (a missing, truncated or corrupt one is an InputError naming it)."""
    info = Path(info_path)
    root = info.parent.parent
    try:
        document = json.loads(info.read_text())
    except OSError as exc:
        raise InputError(f"{info}: cannot read the database info file ({exc.strerror}); build it "
                         f"with st3d-ld database {root}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{info}: unreadable database info file (truncated or corrupt: {exc}); "
                         f"rebuild with st3d-ld database {root}") from exc
    manifest = document.get("manifest") if isinstance(document, dict) else None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"{info}: not a database written by st3d-ld database; rebuild with "
                         f"st3d-ld database {root}")
    rebuild = rebuild_hint(root, manifest.get("split"))
    if manifest.get("version") != VERSION:
        raise InputError(f"{info}: database format version {manifest.get('version')!r}, this "
                         f"version reads {VERSION}; {rebuild}")
    points = _load_array(info, manifest.get("points"), "points", rebuild)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InputError(f"{info}: the points file should be (P, C >= 3), got {points.shape}; "
                         f"{rebuild}")
    ring = None
    if manifest.get("with_ring"):
        ring = _load_array(info, manifest.get("ring"), "ring", rebuild)
        if ring.shape != (len(points),):
            raise InputError(f"{info}: the ring file has shape {ring.shape}, the points "
                             f"({len(points)},); {rebuild}")
    _check_entries(info, document.get("infos"), len(points), rebuild)
    return GtDatabase(info, manifest, document["infos"], points, ring)
