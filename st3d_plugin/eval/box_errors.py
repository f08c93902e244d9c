"""How far a detector's boxes are from the cars they found: the errors that decide IoU 0.7.

A ground-truth box of the class is matched to the best-scored detection of the class whose BEV
centre lies within ``max_distance`` of its own and whose score is at least ``min_score`` (one
detection per ground truth, the best first; a detection serves one ground truth). Over the
matches, in the camera frame of KITTI's files:

- ``centre``: BEV centre distance (m);
- ``heading``: the heading difference in [0, 180] degrees; ``flipped``: the share above 90
  (the direction bin chose the wrong half turn); ``heading_mod_pi``: the difference with that
  half turn forgiven;
- ``bottom``: detection's bottom minus the ground truth's, up positive (m);
- ``length``, ``width``, ``height``: detection minus ground truth (m).

Each reports the median and the 10th / 90th percentiles (p90 of absolute values for the centre
and heading).
"""
from __future__ import annotations

from typing import Dict, Sequence

import numpy as np

from st3d_plugin.formats.kitti import Annotations

QUANTILES = (10, 50, 90)


def _matches(gt: Annotations, dt: Annotations, class_name: str, max_distance: float,
             min_score: float) -> np.ndarray:
    """(K, 2) rows (gt index, detection index)."""
    gt_rows = np.flatnonzero(gt["name"] == class_name)
    scores = dt.get("score", np.zeros(len(dt["name"])))
    dt_rows = np.flatnonzero((dt["name"] == class_name) & (scores >= min_score))
    if not len(gt_rows) or not len(dt_rows):
        return np.zeros((0, 2), dtype=np.int64)
    gt_xz = gt["location"][gt_rows][:, [0, 2]]
    dt_xz = dt["location"][dt_rows][:, [0, 2]]
    distance = np.linalg.norm(gt_xz[:, None, :] - dt_xz[None, :, :], axis=-1)  # (G, D)
    distance[distance > max_distance] = np.inf
    free = np.ones(len(gt_rows), dtype=bool)
    pairs = []
    for d in np.argsort(-scores[dt_rows], kind="stable"):  # best-scored detections first
        candidates = np.where(free, distance[:, d], np.inf)
        g = int(np.argmin(candidates))
        if np.isfinite(candidates[g]):
            pairs.append((gt_rows[g], dt_rows[d]))
            free[g] = False
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _summary(values: np.ndarray) -> Dict[str, float]:
    if not len(values):
        return {f"p{q}": float("nan") for q in QUANTILES}
    return {f"p{q}": float(np.percentile(values, q)) for q in QUANTILES}


def box_errors(gt_annos: Sequence[Annotations], dt_annos: Sequence[Annotations],
               class_name: str = "Car", max_distance: float = 1.0,
               min_score: float = 0.3) -> Dict[str, object]:
    """The error statistics above over frames of ground-truth and detection annotations."""
    rows = []
    for gt, dt in zip(gt_annos, dt_annos):
        for g, d in _matches(gt, dt, class_name, max_distance, min_score):
            rows.append(np.concatenate([gt["location"][g], gt["dimensions"][g],
                                        [gt["rotation_y"][g]], dt["location"][d],
                                        dt["dimensions"][d], [dt["rotation_y"][d]]]))
    gt_count = int(sum((gt["name"] == class_name).sum() for gt in gt_annos))
    table = np.array(rows).reshape(-1, 14)
    gt_loc, gt_dim, gt_ry = table[:, 0:3], table[:, 3:6], table[:, 6]
    dt_loc, dt_dim, dt_ry = table[:, 7:10], table[:, 10:13], table[:, 13]
    turn = np.abs((dt_ry - gt_ry + np.pi) % (2 * np.pi) - np.pi)  # [0, pi]
    centre = np.linalg.norm(dt_loc[:, [0, 2]] - gt_loc[:, [0, 2]], axis=1)
    out: Dict[str, object] = {
        "class": class_name, "ground_truths": gt_count, "matched": len(table),
        "centre_m": {"median": float(np.median(centre)) if len(table) else float("nan"),
                     "p90": float(np.percentile(centre, 90)) if len(table) else float("nan")},
        "heading_deg": {"median": float(np.degrees(np.median(turn))) if len(table)
                        else float("nan"),
                        "p90": float(np.degrees(np.percentile(turn, 90))) if len(table)
                        else float("nan")},
        "flipped": float((turn > np.pi / 2).mean()) if len(table) else float("nan"),
        "heading_mod_pi_deg": _summary(np.degrees(np.minimum(turn, np.pi - turn))),
        "bottom_m": _summary(gt_loc[:, 1] - dt_loc[:, 1]),  # camera y points down
        "length_m": _summary(dt_dim[:, 0] - gt_dim[:, 0]),
        "height_m": _summary(dt_dim[:, 1] - gt_dim[:, 1]),
        "width_m": _summary(dt_dim[:, 2] - gt_dim[:, 2]),
    }
    return out
