"""Pseudo labels: ST3D's score bands and a bank stored per update in a safe format.

A pseudo box is a row [x, y, z, dx, dy, dz, heading, label, score]. Boxes scored below
NEG_THRESH are dropped (negatives: background), boxes between NEG_THRESH and SCORE_THRESH keep a
negated label (ignored: no classification or regression loss), the rest are positives. The bank
is written as ``ps_label_e{epoch}.npz`` (plain arrays, no pickle) atomically, so a killed run
resumes from the newest complete file.
"""
from __future__ import annotations

import io
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, Optional, Sequence

import numpy as np

from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_bytes
from st3d_plugin.ops.box_np import limit_period

BOX_COLUMNS = 9  # box7, label (negative = ignored), score
FILE_PATTERN = re.compile(r"ps_label_e(\d+)\.npz$")


@dataclass
class FramePseudoLabels:
    """One frame's pseudo boxes with the scores and the memory-voting counter of each box."""

    boxes: np.ndarray  # (N, 9)
    cls_scores: np.ndarray  # (N,)
    iou_scores: np.ndarray  # (N,), NaN where the detector has no IoU branch
    memory_counter: np.ndarray  # (N,) int: consecutive updates in which the box was not seen

    @classmethod
    def empty(cls) -> "FramePseudoLabels":
        return cls(np.zeros((0, BOX_COLUMNS), np.float32), np.zeros(0, np.float32),
                   np.zeros(0, np.float32), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.boxes)

    def select(self, mask: np.ndarray) -> "FramePseudoLabels":
        return FramePseudoLabels(self.boxes[mask], self.cls_scores[mask], self.iou_scores[mask],
                                 self.memory_counter[mask])

    @staticmethod
    def concatenate(parts: Sequence["FramePseudoLabels"]) -> "FramePseudoLabels":
        if not parts:
            return FramePseudoLabels.empty()
        return FramePseudoLabels(*(np.concatenate([getattr(p, name) for p in parts])
                                   for name in ("boxes", "cls_scores", "iou_scores",
                                                "memory_counter")))

    @property
    def num_positive(self) -> int:
        return int((self.boxes[:, 7] > 0).sum())

    @property
    def num_ignored(self) -> int:
        return int((self.boxes[:, 7] < 0).sum())


def _per_class(thresholds: Sequence[float], labels: np.ndarray, name: str) -> np.ndarray:
    thresholds = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if len(thresholds) == 1:
        return np.full(len(labels), thresholds[0])
    if labels.size and labels.max() > len(thresholds):
        raise InputError(f"{name} has {len(thresholds)} values but a prediction has class "
                         f"{int(labels.max())}; give one value per class or a single value")
    return thresholds[labels - 1]


def score_bands(boxes: np.ndarray, labels: np.ndarray, scores: np.ndarray,
                score_thresh: Sequence[float], neg_thresh: Sequence[float],
                cls_scores: Optional[np.ndarray] = None,
                iou_scores: Optional[np.ndarray] = None) -> FramePseudoLabels:
    """Turn one frame's predictions (labels 1..K) into positive / ignored pseudo boxes."""
    labels = np.asarray(labels, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float32)
    neg = _per_class(neg_thresh, labels, "NEG_THRESH")
    pos = _per_class(score_thresh, labels, "SCORE_THRESH")
    if np.any(neg > pos):
        raise InputError(f"NEG_THRESH={list(neg_thresh)} should be <= SCORE_THRESH="
                         f"{list(score_thresh)}")
    keep = scores >= neg
    signed = np.where(scores < pos, -labels, labels)[keep]
    kept = np.asarray(boxes, np.float32)[keep, :7].copy()
    kept[:, 6] = limit_period(kept[:, 6], 0.5, 2 * np.pi)  # headings in [-pi, pi), as KITTI's
    rows = np.column_stack([kept, signed, scores[keep]])
    n = int(keep.sum())
    cls = np.asarray(cls_scores, np.float32)[keep] if cls_scores is not None else scores[keep]
    iou = np.asarray(iou_scores, np.float32)[keep] if iou_scores is not None \
        else np.full(n, np.nan, np.float32)
    return FramePseudoLabels(rows.astype(np.float32), cls, iou, np.zeros(n, np.int64))


class PseudoLabelBank:
    """Pseudo labels of every target frame, saved once per update and reloaded on resume."""

    def __init__(self, frames: Optional[Dict[str, FramePseudoLabels]] = None):
        self.frames: Dict[str, FramePseudoLabels] = dict(frames or {})

    def __contains__(self, frame_id: str) -> bool:
        return frame_id in self.frames

    def __getitem__(self, frame_id: str) -> FramePseudoLabels:
        return self.frames[frame_id]

    def __setitem__(self, frame_id: str, labels: FramePseudoLabels) -> None:
        self.frames[frame_id] = labels

    def __len__(self) -> int:
        return len(self.frames)

    def counts(self) -> tuple[int, int]:
        """(positive, ignored) boxes over all frames."""
        return (sum(f.num_positive for f in self.frames.values()),
                sum(f.num_ignored for f in self.frames.values()))

    def save(self, path: Path) -> None:
        ids = sorted(self.frames)
        parts = [self.frames[i] for i in ids]
        merged = FramePseudoLabels.concatenate(parts)
        buffer = io.BytesIO()
        np.savez(buffer, frame_ids=np.array(ids, dtype=np.str_),
                 offsets=np.cumsum([0] + [len(p) for p in parts]).astype(np.int64),
                 boxes=merged.boxes, cls_scores=merged.cls_scores, iou_scores=merged.iou_scores,
                 memory_counter=merged.memory_counter)
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: Path) -> "PseudoLabelBank":
        """Read a bank written by :meth:`save`; anything else is rejected with the file named."""
        keys = ("frame_ids", "offsets", "boxes", "cls_scores", "iou_scores", "memory_counter")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in keys if k not in data.files]
                if missing:
                    raise InputError(f"{path}: not a pseudo-label file (lacks {missing})")
                arrays = {k: data[k] for k in keys}
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            raise InputError(f"{path}: corrupt or truncated pseudo-label file ({exc})") from exc
        offsets, total = arrays["offsets"], len(arrays["boxes"])
        if (arrays["boxes"].ndim != 2 or arrays["boxes"].shape[1] != BOX_COLUMNS
                or len(offsets) != len(arrays["frame_ids"]) + 1 or offsets[0] != 0
                or offsets[-1] != total or np.any(np.diff(offsets) < 0)
                or any(len(arrays[k]) != total
                       for k in ("cls_scores", "iou_scores", "memory_counter"))
                or not np.isfinite(arrays["boxes"]).all()):
            raise InputError(f"{path}: inconsistent pseudo-label arrays (shapes or offsets)")
        frames = {}
        for index, frame_id in enumerate(arrays["frame_ids"]):
            rows = slice(offsets[index], offsets[index + 1])
            frames[str(frame_id)] = FramePseudoLabels(
                arrays["boxes"][rows], arrays["cls_scores"][rows], arrays["iou_scores"][rows],
                arrays["memory_counter"][rows].astype(np.int64))
        return cls(frames)


def bank_path(directory: Path, epoch: int) -> Path:
    return Path(directory) / f"ps_label_e{epoch}.npz"


def latest_bank(directory: Path, start_epoch: int) -> Optional[tuple[int, Path]]:
    """The newest saved update at or before ``start_epoch`` (the resume point), if any."""
    found = []
    for path in Path(directory).glob("ps_label_e*.npz"):
        match = FILE_PATTERN.search(path.name)
        if match and int(match.group(1)) <= start_epoch:
            found.append((int(match.group(1)), path))
    return max(found) if found else None


def update_epochs(total_epochs: int, update_list: Iterable[int], interval: int) -> list[int]:
    """Epochs at whose start ST3D refreshes pseudo labels: the listed ones and every
    ``interval``-th epoch after the first (UPDATE_PSEUDO_LABEL, UPDATE_PSEUDO_LABEL_INTERVAL)."""
    if interval < 1:
        raise InputError(f"UPDATE_PSEUDO_LABEL_INTERVAL={interval} should be >= 1")
    listed = set(int(e) for e in update_list)
    return [e for e in range(total_epochs) if e in listed or (e % interval == 0 and e != 0)]
