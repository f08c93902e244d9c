"""The official KITTI object evaluation (devkit ``evaluate_object.cpp`` as ported by OpenPCDet's
``kitti_object_eval_python``), re-implemented with the greedy matching vectorised over frames and
score thresholds.

Per class, difficulty and metric (2-D bbox, BEV, 3-D): ground truths of the class that pass the
difficulty limits count; the others of the class and the neighbouring class (Van for Car,
Person_sitting for Pedestrian) are "ignored" (matching one is neither a TP nor an FP); detections
whose 2-D box is lower than the difficulty's minimum height are ignored too; for the 2-D metric,
unmatched detections inside DontCare regions are not false positives. Score thresholds are the 41
recall sample points of the official ``get_thresholds``; AP averages the suffix-maximum precision
at 11 (0, 0.1, ..., 1) or 40 (1/40, ..., 1) recall positions, in percent.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Mapping, Optional, Sequence

import numpy as np

from st3d_plugin.errors import InputError
from st3d_plugin.eval.overlap import camera_boxes, paired_box_overlaps, paired_image_overlap
from st3d_plugin.formats.kitti import MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, Annotations

Results = Dict[str, Dict[str, Dict[str, Dict[str, float]]]]

DEFAULT_MIN_OVERLAP = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5, "Van": 0.7,
                       "Person_sitting": 0.5, "Truck": 0.7}
NEIGHBOUR_CLASS = {"car": "van", "pedestrian": "person_sitting"}
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d")
NUM_SAMPLE_POINTS = 41
NO_ALPHA = -10  # the alpha value that marks detections without an observation angle
_GT_KEYS = ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location",
            "rotation_y")


@dataclass
class _ClassData:
    """One class's frames as padded arrays, frames sorted by ground-truth count (descending)."""

    overlaps: Dict[str, np.ndarray]  # metric -> (F, D, G)
    gt_ignore: np.ndarray  # (3, F, G): 0 counts, 1 ignored, -1 padding
    det_ignore: np.ndarray  # (3, F, D)
    scores: np.ndarray  # (F, D)
    gt_alpha: np.ndarray  # (F, G)
    det_alpha: np.ndarray  # (F, D)
    dontcare_cover: np.ndarray  # (F, D): largest share of the detection inside a DontCare box


@dataclass
class _Statistics:
    tp: np.ndarray  # (T,)
    fp: np.ndarray
    similarity: np.ndarray
    tp_scores: np.ndarray  # scores of the true positives (the threshold-collection pass)


def _check_annotations(gt_annos: Sequence[Annotations], dt_annos: Sequence[Annotations]) -> None:
    if len(gt_annos) != len(dt_annos):
        raise InputError(f"len(gt_annos)={len(gt_annos)} should equal len(dt_annos)="
                         f"{len(dt_annos)}")
    if not gt_annos:
        raise InputError("gt_annos is empty: there are no frames to evaluate")
    for kind, annos_list, keys in (("gt_annos", gt_annos, _GT_KEYS),
                                   ("dt_annos", dt_annos, _GT_KEYS + ("score",))):
        for i, annos in enumerate(annos_list):
            missing = [key for key in keys if key not in annos]
            if missing:
                raise InputError(f"{kind}[{i}] lacks {', '.join(missing)}")
            count = len(annos["name"])
            if any(len(annos[key]) != count for key in keys):
                raise InputError(f"{kind}[{i}] has fields of different lengths")


@dataclass
class _Flat:
    """All frames' objects concatenated, with the frame each belongs to."""

    frame: np.ndarray  # (N,)
    fields: Dict[str, np.ndarray]
    boxes: np.ndarray  # (N, 7) LiDAR-style boxes of the camera boxes

    @classmethod
    def of(cls, annos_list: Sequence[Annotations], keys: Sequence[str]) -> "_Flat":
        counts = [len(annos["name"]) for annos in annos_list]
        shapes = {"bbox": (-1, 4), "dimensions": (-1, 3), "location": (-1, 3)}
        fields = {}
        for key in keys:
            parts = [np.asarray(annos[key]).reshape(shapes.get(key, (-1,))) for annos in annos_list]
            fields[key] = np.concatenate(parts) if key == "name" else \
                np.concatenate(parts).astype(np.float64)
        fields["name"] = fields["name"].astype(str)
        boxes = camera_boxes(fields["location"], fields["dimensions"], fields["rotation_y"])
        return cls(np.repeat(np.arange(len(annos_list)), counts), fields, boxes)


def _slots(frame: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Per selected object its slot within its frame, and the count per frame."""
    counts = np.bincount(frame, minlength=num_frames)
    starts = np.cumsum(counts) - counts
    return np.arange(len(frame)) - starts[frame], counts


def _scatter(values: np.ndarray, rows: np.ndarray, slots: np.ndarray, shape: tuple,
             fill: float) -> np.ndarray:
    out = np.full(shape + values.shape[1:], fill, dtype=np.float64)
    out[rows, slots] = values
    return out


def _pair_mask(count_a: np.ndarray, width_a: int, count_b: np.ndarray, width_b: int
               ) -> np.ndarray:
    """(F, width_a, width_b) bool: both slots hold a real entry of the frame."""
    return ((np.arange(width_a) < count_a[:, None])[:, :, None]
            & (np.arange(width_b) < count_b[:, None])[:, None, :])


def _class_data(gt: _Flat, dt: _Flat, num_frames: int, class_name: str) -> _ClassData:
    name = class_name.lower()
    gt_names = np.char.lower(gt.fields["name"])
    g = np.flatnonzero((gt_names == name) | (gt_names == NEIGHBOUR_CLASS.get(name)))
    d = np.flatnonzero(np.char.lower(dt.fields["name"]) == name)
    c = np.flatnonzero(gt.fields["name"] == "DontCare")
    g_slot, g_count = _slots(gt.frame[g], num_frames)
    d_slot, d_count = _slots(dt.frame[d], num_frames)
    c_slot, c_count = _slots(gt.frame[c], num_frames)
    order = np.argsort(-g_count, kind="stable")  # rows sorted by ground-truth count
    row = np.empty(num_frames, dtype=np.int64)
    row[order] = np.arange(num_frames)
    g_count, d_count, c_count = g_count[order], d_count[order], c_count[order]
    # at least one (padding) slot each, so that the arg-max steps never see an empty axis
    width_g, width_d, width_c = (max(int(n.max(initial=0)), 1) for n in (g_count, d_count, c_count))

    def gts(values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        return _scatter(values[g], row[gt.frame[g]], g_slot, (num_frames, width_g), fill)

    def dets(values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        return _scatter(values[d], row[dt.frame[d]], d_slot, (num_frames, width_d), fill)

    gt_bbox, det_bbox = gts(gt.fields["bbox"]), dets(dt.fields["bbox"])
    gt_box, det_box = gts(gt.boxes), dets(dt.boxes)
    frame, det_slot, gt_slot = np.nonzero(_pair_mask(d_count, width_d, g_count, width_g))
    pairs = paired_box_overlaps(det_box[frame, det_slot], gt_box[frame, gt_slot])
    pairs["bbox"] = paired_image_overlap(det_bbox[frame, det_slot], gt_bbox[frame, gt_slot])
    overlaps = {}
    for metric in METRICS:
        overlaps[metric] = np.zeros((num_frames, width_d, width_g))
        overlaps[metric][frame, det_slot, gt_slot] = pairs[metric]

    dc_bbox = _scatter(gt.fields["bbox"][c], row[gt.frame[c]], c_slot, (num_frames, width_c), 0.0)
    cover = np.zeros((num_frames, width_d, width_c))
    frame, det_slot, dc_slot = np.nonzero(_pair_mask(d_count, width_d, c_count, width_c))
    cover[frame, det_slot, dc_slot] = paired_image_overlap(
        det_bbox[frame, det_slot], dc_bbox[frame, dc_slot], criterion=0)

    gt_real = np.arange(width_g) < g_count[:, None]
    det_real = np.arange(width_d) < d_count[:, None]
    gt_height = gt_bbox[..., 3] - gt_bbox[..., 1]
    det_height = np.abs(det_bbox[..., 3] - det_bbox[..., 1])
    valid_class = gts((gt_names == name).astype(np.float64)) > 0
    occluded, truncated = gts(gt.fields["occluded"]), gts(gt.fields["truncated"])
    gt_ignore = np.full((3,) + gt_real.shape, -1, dtype=np.int8)
    det_ignore = np.full((3,) + det_real.shape, -1, dtype=np.int8)
    for level in range(3):
        too_hard = ((occluded > MAX_OCCLUSION[level]) | (truncated > MAX_TRUNCATION[level])
                    | (gt_height <= MIN_HEIGHT[level]))
        gt_ignore[level][gt_real] = np.where(valid_class & ~too_hard, 0, 1)[gt_real]
        det_ignore[level][det_real] = (det_height < MIN_HEIGHT[level])[det_real]
    return _ClassData(
        overlaps=overlaps, gt_ignore=gt_ignore, det_ignore=det_ignore,
        scores=dets(dt.fields["score"], -np.inf), gt_alpha=gts(gt.fields["alpha"]),
        det_alpha=dets(dt.fields["alpha"]), dontcare_cover=cover.max(axis=2, initial=0.0))


def _match(overlaps: np.ndarray, gt_ignore: np.ndarray, det_ignore: np.ndarray,
           scores: np.ndarray, min_overlap: float, thresholds: Optional[np.ndarray],
           alphas: Optional[tuple] = None, dontcare_cover: Optional[np.ndarray] = None
           ) -> _Statistics:
    """The official greedy assignment (``compute_statistics_jit``) for all frames at once.

    Without ``thresholds`` (the collection pass) each ground truth takes the highest-scored
    overlapping detection. With them, detections below each threshold drop out and each ground
    truth takes the unassigned detection of largest overlap, an ignored one only when no counted
    one overlaps. Ground truths are visited in file order, frame by frame in parallel.
    """
    frames, width_d, width_g = overlaps.shape
    by_score = thresholds is None
    usable = (det_ignore != -1)[None]
    if not by_score:
        usable = usable & (scores[None] >= thresholds[:, None, None])
    count_t = usable.shape[0]
    assigned = np.zeros((count_t, frames, width_d), dtype=bool)
    tp = np.zeros(count_t, dtype=np.int64)
    similarity = np.zeros(count_t)
    tp_scores = []
    gt_count = (gt_ignore != -1).sum(axis=1)
    for k in range(width_g):
        n = int(np.count_nonzero(gt_count > k))  # frames are sorted by ground-truth count
        overlap = overlaps[:n, :, k]
        candidate = usable[:, :n] & ~assigned[:, :n] & (overlap > min_overlap)[None]
        found = candidate.any(axis=-1)
        if by_score:
            pick = np.where(candidate, scores[None, :n], -np.inf).argmax(axis=-1)
        else:
            counted = candidate & (det_ignore[None, :n] == 0)
            best = np.where(counted, overlap[None], -np.inf).argmax(axis=-1)
            first_ignored = (candidate & (det_ignore[None, :n] == 1)).argmax(axis=-1)
            pick = np.where(counted.any(axis=-1), best, first_ignored)
        rows = np.arange(n)[None]
        gt_counts = (gt_ignore[:n, k] == 0)[None]
        is_tp = found & gt_counts & (det_ignore[rows, pick] == 0)
        tp += is_tp.sum(axis=-1)
        t_index, f_index = np.nonzero(found)
        assigned[t_index, f_index, pick[t_index, f_index]] = True
        if by_score:
            tp_scores.append(np.broadcast_to(scores[rows, pick], is_tp.shape)[is_tp])
        if alphas is not None:
            delta = alphas[0][None, :n, k] - alphas[1][rows, pick]
            similarity += np.where(is_tp, (1.0 + np.cos(delta)) / 2.0, 0.0).sum(axis=-1)
    remaining = usable & ~assigned & (det_ignore == 0)[None]
    fp = remaining.sum(axis=(1, 2))
    if dontcare_cover is not None:
        fp -= (remaining & (dontcare_cover > min_overlap)[None]).sum(axis=(1, 2))
    return _Statistics(tp=tp, fp=fp, similarity=similarity,
                       tp_scores=np.concatenate(tp_scores) if tp_scores else np.zeros(0))


def score_thresholds(tp_scores: np.ndarray, num_gt: int,
                     num_points: int = NUM_SAMPLE_POINTS) -> np.ndarray:
    """The official ``get_thresholds``: walk the true-positive scores from the highest and keep
    the one whose recall is closest to each of the ``num_points`` evenly spaced recall targets."""
    scores = np.sort(np.asarray(tp_scores, dtype=np.float64))[::-1]
    count = len(scores)
    index = np.arange(count)
    left = (index + 1) / max(num_gt, 1)
    right = np.where(index < count - 1, (index + 2) / max(num_gt, 1), left)
    picked, current, start = [], 0.0, 0
    while start < count:
        closer_later = (right[start:] - current) < (current - left[start:])
        take = ~closer_later | (index[start:] == count - 1)
        chosen = start + int(np.argmax(take))
        picked.append(scores[chosen])
        current += 1 / (num_points - 1.0)
        start = chosen + 1
    return np.array(picked)


def _suffix_max(values: np.ndarray) -> np.ndarray:
    return np.maximum.accumulate(values[::-1])[::-1]


def _curves(data: _ClassData, metric: str, level: int, min_overlap: float, with_aos: bool
            ) -> tuple[np.ndarray, np.ndarray]:
    """Precision and orientation-similarity curves (NUM_SAMPLE_POINTS,) as the official code."""
    inputs = dict(overlaps=data.overlaps[metric], gt_ignore=data.gt_ignore[level],
                  det_ignore=data.det_ignore[level], scores=data.scores, min_overlap=min_overlap)
    num_valid_gt = int((data.gt_ignore[level] == 0).sum())
    thresholds = score_thresholds(_match(thresholds=None, **inputs).tp_scores, num_valid_gt)
    precision = np.zeros(NUM_SAMPLE_POINTS)
    orientation = np.zeros(NUM_SAMPLE_POINTS)
    if len(thresholds) == 0:
        return precision, orientation
    stats = _match(thresholds=thresholds[:NUM_SAMPLE_POINTS],
                   alphas=(data.gt_alpha, data.det_alpha) if with_aos else None,
                   dontcare_cover=data.dontcare_cover if metric == "bbox" else None, **inputs)
    detections = stats.tp + stats.fp
    with np.errstate(divide="ignore", invalid="ignore"):
        precision_t = np.where(detections > 0, stats.tp / detections, 0.0)
        orientation_t = np.where(detections > 0, stats.similarity / detections, 0.0)
    precision[:len(precision_t)] = _suffix_max(precision_t)
    orientation[:len(orientation_t)] = _suffix_max(orientation_t)
    return precision, orientation


def average_precision(precision: np.ndarray) -> Dict[str, float]:
    """R11 (recall 0, 0.1, ..., 1) and R40 (recall 1/40, ..., 1) AP, in percent, of a 41-point
    precision curve."""
    return {"R11": float(precision[0::4].sum() / 11 * 100),
            "R40": float(precision[1:].sum() / 40 * 100)}


def evaluate(gt_annos: Sequence[Annotations], dt_annos: Sequence[Annotations],
             classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
             min_overlaps: Optional[Mapping[str, float]] = None) -> Results:
    """KITTI AP of camera-frame detections against labels, frame by frame in the same order.

    Returns ``results[class][metric][R11|R40][easy|moderate|hard]`` in percent, metric in bbox,
    bev, 3d and, when the detections carry observation angles (alpha != -10), aos.
    ``min_overlaps`` maps class -> IoU threshold (default: the official 0.7 / 0.5 / 0.5).
    """
    _check_annotations(gt_annos, dt_annos)
    overlaps = dict(DEFAULT_MIN_OVERLAP, **(min_overlaps or {}))
    unknown = [name for name in classes if name not in DEFAULT_MIN_OVERLAP]
    if unknown:
        raise InputError(f"classes={unknown} should be among {sorted(DEFAULT_MIN_OVERLAP)}")
    first = next((dt for dt in dt_annos if len(dt["name"])), None)
    with_aos = first is not None and float(first["alpha"][0]) != NO_ALPHA
    gt_flat, dt_flat = _Flat.of(gt_annos, _GT_KEYS), _Flat.of(dt_annos, _GT_KEYS + ("score",))
    results: Results = {}
    for class_name in classes:
        data = _class_data(gt_flat, dt_flat, len(gt_annos), class_name)
        per_class: Dict[str, Dict[str, Dict[str, float]]] = {}
        for metric in METRICS:
            table: Dict[str, Dict[str, float]] = {"R11": {}, "R40": {}}
            aos_table: Dict[str, Dict[str, float]] = {"R11": {}, "R40": {}}
            for level, difficulty in enumerate(DIFFICULTIES):
                precision, orientation = _curves(data, metric, level, overlaps[class_name],
                                                 with_aos and metric == "bbox")
                for kind, value in average_precision(precision).items():
                    table[kind][difficulty] = value
                for kind, value in average_precision(orientation).items():
                    aos_table[kind][difficulty] = value
            per_class[metric] = table
            if with_aos and metric == "bbox":
                per_class["aos"] = aos_table
        results[class_name] = per_class
    return results


def format_results(results: Results, min_overlaps: Optional[Mapping[str, float]] = None) -> str:
    """The result table in OpenPCDet's layout (one block per class and AP kind)."""
    overlaps = dict(DEFAULT_MIN_OVERLAP, **(min_overlaps or {}))
    lines = []
    for class_name, per_class in results.items():
        iou = overlaps[class_name]
        for kind in ("R11", "R40"):
            label = "AP" if kind == "R11" else "AP_R40"
            lines.append(f"{class_name} {label}@{iou:.2f}, {iou:.2f}, {iou:.2f}:")
            for metric in ("bbox", "bev", "3d", "aos"):
                if metric in per_class:
                    values = ", ".join(f"{per_class[metric][kind][d]:.4f}" for d in DIFFICULTIES)
                    lines.append(f"{metric:<4} AP:{values}")
    return "\n".join(lines) + "\n"
