"""Pseudo-label score bands calibrated on labelled source data, for the model that labels.

ST3D's bands (SCORE_THRESH 0.6: a positive pseudo label; below NEG_THRESH 0.2: background) fit
a well-trained SECOND-IoU's scores. A model trained on a CPU budget scores lower and differently
(one detector's 0.4 may be another's 0.7), and fixed bands then leave self-training with almost
no positives, or with many wrong ones. So the bands are read off the labelling model's own
precision: it detects on a labelled SOURCE split (``DATA_CONFIG``'s test split, as it is: never
a thinned copy, which in the single-dataset setting would be the target's val split itself), a
detection counts as right when its best BEV IoU with a labelled box of its class reaches
``MATCH_IOU``, and

- SCORE_THRESH is the lowest score above which ``POSITIVE_PRECISION`` of the detections are
  right;
- NEG_THRESH the lowest score above which ``NEGATIVE_PRECISION`` are right (boxes below it are
  dropped as background; between the two they are ignore regions).

No target label is read.
"""
from __future__ import annotations

from typing import Any, Dict, Iterable, List, Mapping, Sequence

import numpy as np
import torch

from st3d_plugin.engine.evaluation import predict
from st3d_plugin.eval.overlap import camera_boxes
from st3d_plugin.ops.iou import boxes_bev_iou


def best_overlaps(gt: Mapping[str, np.ndarray], det: Mapping[str, np.ndarray],
                  class_name: str) -> np.ndarray:
    """(D,) best BEV IoU of each ``class_name`` detection with a ``class_name`` box (camera-frame
    KITTI annotations)."""
    gt_mask, det_mask = gt["name"] == class_name, det["name"] == class_name
    if not det_mask.any() or not gt_mask.any():
        return np.zeros(int(det_mask.sum()))
    boxes = [torch.from_numpy(camera_boxes(a["location"][m], a["dimensions"][m],
                                           a["rotation_y"][m])).double()
             for a, m in ((det, det_mask), (gt, gt_mask))]
    return boxes_bev_iou(*boxes).max(dim=1).values.numpy()


def lowest_score_with_precision(scores: np.ndarray, right: np.ndarray, precision: float
                                ) -> float:
    """The lowest score s such that, of the detections scored >= s, at least ``precision`` are
    right (1.0 when no threshold reaches it)."""
    order = np.argsort(-scores, kind="stable")
    ranked = scores[order]
    cumulative = np.cumsum(right[order]) / np.arange(1, len(order) + 1)
    group_end = np.append(ranked[1:] < ranked[:-1], True)  # all of a tied score counted
    reached = np.flatnonzero((cumulative >= precision) & group_end)
    return float(ranked[reached[-1]]) if len(reached) else 1.0


def calibrate_bands(model: torch.nn.Module, loader: Iterable, dataset: Any,
                    class_names: Sequence[str], positive_precision: float,
                    negative_precision: float, match_iou: float, device: torch.device,
                    progress: bool = True) -> Dict[str, Any]:
    """SCORE_THRESH / NEG_THRESH (one per class) of ``model`` on a labelled split, with what
    they rest on (detections, precision, recall of the labelled boxes per band)."""
    found = predict(model, loader, device, progress)
    det_annos = [dataset.predictions_to_annotations(pred, frame_id) for frame_id, pred in found]
    gt_annos = [dataset.get_annotations(frame_id) for frame_id, _ in found]
    score_thresh: List[float] = []
    neg_thresh: List[float] = []
    report: Dict[str, Any] = {}
    for name in class_names:
        scores = np.concatenate([d["score"][d["name"] == name] for d in det_annos] or
                                [np.zeros(0)])
        right = np.concatenate([best_overlaps(g, d, name) for g, d in zip(gt_annos, det_annos)]
                               or [np.zeros(0)]) >= match_iou
        positive = lowest_score_with_precision(scores, right, positive_precision)
        negative = min(lowest_score_with_precision(scores, right, negative_precision), positive)
        objects = int(sum((g["name"] == name).sum() for g in gt_annos))
        score_thresh.append(positive)
        neg_thresh.append(negative)
        report[name] = {
            "frames": len(found), "objects": objects, "detections": int(len(scores)),
            "SCORE_THRESH": positive, "NEG_THRESH": negative,
            "positives": int((scores >= positive).sum()),
            "right_positives": int(right[scores >= positive].sum()),
            "ignored": int(((scores >= negative) & (scores < positive)).sum()),
            "right_ignored": int(right[(scores >= negative) & (scores < positive)].sum()),
        }
    return {"SCORE_THRESH": score_thresh, "NEG_THRESH": neg_thresh, "classes": report,
            "POSITIVE_PRECISION": positive_precision, "NEGATIVE_PRECISION": negative_precision,
            "MATCH_IOU": match_iou}
