"""Greedy rotated NMS on the exact BEV IoU, with OpenPCDet's nms_gpu semantics (suppress
IoU > threshold)."""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from st3d_plugin.ops.iou import bev_iou_upper_bound, paired_boxes_bev_iou

_ROW_BLOCK = 256  # boxes settled per pair of vectorised IoU calls
_BOUND_SLACK = 1e-6  # IoU the bound may lose to rounding


def _candidates(boxes: torch.Tensor, rows: np.ndarray, cols: np.ndarray,
                iou_threshold: float) -> np.ndarray:
    """(P, 2) pairs (i in rows, j in cols, j > i) whose IoU can exceed the threshold by the
    axis-aligned bound (:func:`bev_iou_upper_bound`, with a little slack for rounding); sorted
    by i."""
    if not rows.size or not cols.size:
        return np.zeros((0, 2), dtype=np.int64)
    rows_t = torch.as_tensor(rows, device=boxes.device)
    cols_t = torch.as_tensor(cols, device=boxes.device)
    bound = bev_iou_upper_bound(boxes[rows_t, None, :], boxes[None, cols_t, :])
    meet = (bound > iou_threshold - _BOUND_SLACK) & (bound > 0) & \
        (cols_t[None, :] > rows_t[:, None])
    i, j = (index.cpu().numpy() for index in torch.nonzero(meet, as_tuple=True))
    return np.column_stack([rows[i], cols[j]])


def _overlapping(boxes: torch.Tensor, rows: np.ndarray, cols: np.ndarray,
                 iou_threshold: float) -> np.ndarray:
    """The :func:`_candidates` pairs whose exact BEV IoU is above the threshold, sorted by i."""
    pairs = _candidates(boxes, rows, cols, iou_threshold)
    if not len(pairs):
        return pairs
    index = torch.as_tensor(pairs, device=boxes.device)
    iou = paired_boxes_bev_iou(boxes[index[:, 0]], boxes[index[:, 1]])
    return pairs[(iou > iou_threshold).cpu().numpy()]


def rotated_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
                pre_max_size: Optional[int] = None, post_max_size: Optional[int] = None
                ) -> torch.Tensor:
    """Indices into ``boxes`` (N, 7) of the kept boxes, in descending score order.

    The top ``pre_max_size`` boxes by score enter; at most ``post_max_size`` are kept. Boxes are
    taken in score order a block at a time, in two vectorised exact-IoU calls: first among the
    block's unsuppressed boxes, which settles greedily which of them are kept, then between the
    kept ones and the unsuppressed lower-scored boxes after the block. Only pairs whose
    axis-aligned bound lets their IoU exceed the threshold are computed exactly, so near but
    disjoint boxes (most pairs of a dense detector output) cost nothing, and a box suppressed
    inside its block is never compared with the rest. A block costs two calls however many of
    its boxes are kept (one IoU call per kept box cost more than the detector's own step on a
    CPU), and no block is computed after ``post_max_size`` are kept. The result is that of
    plain greedy NMS.
    """
    if boxes.shape[0] != scores.shape[0]:
        raise ValueError(f"boxes has {boxes.shape[0]} rows but scores has {scores.shape[0]}")
    order = torch.argsort(scores, descending=True, stable=True)
    if pre_max_size is not None:
        order = order[:pre_max_size]
    ordered = boxes[order].detach()
    count = len(order)
    suppressed = np.zeros(count, dtype=bool)
    keep: list = []
    limit = count if post_max_size is None else post_max_size
    for start in range(0, count, _ROW_BLOCK):
        if len(keep) >= limit:
            break
        stop = min(start + _ROW_BLOCK, count)
        rows = np.arange(start, stop)
        rows = rows[~suppressed[rows]]
        if not rows.size:
            continue
        inner = _overlapping(ordered, rows, rows, iou_threshold)
        bounds = np.searchsorted(inner[:, 0], np.append(rows, count))
        kept_rows = []
        for k, i in enumerate(rows):
            if suppressed[i]:
                continue
            kept_rows.append(i)
            if len(keep) + len(kept_rows) >= limit:
                break
            suppressed[inner[bounds[k]:bounds[k + 1], 1]] = True
        keep.extend(kept_rows)
        later = np.nonzero(~suppressed[stop:])[0] + stop
        outer = _overlapping(ordered, np.asarray(kept_rows, dtype=np.int64), later,
                             iou_threshold)
        suppressed[outer[:, 1]] = True
    return order[torch.as_tensor(keep, dtype=torch.long, device=order.device)]
