"""``iou3d_nms_cuda`` on the CPU: the functions pcdet's ``iou3d_nms_utils`` calls, with the
compiled extension's in-place contracts, computed by :mod:`st3d_plugin.ops` (one rotated IoU
and one NMS for the whole plugin).

Boxes are pcdet's (N, 7) [x, y, z, dx, dy, dz, heading]. ``nms_gpu`` takes boxes already sorted
by score, fills ``keep`` with the kept indices in that order and returns their count; it
suppresses a box whose BEV IoU with a kept one is above the threshold, as the CUDA kernel does.
``nms_normal_gpu`` is the same on axis-aligned boxes (the kernel ignores the heading).
"""
from __future__ import annotations

import torch

from st3d_plugin.ops.iou import boxes_bev_intersection, boxes_bev_iou
from st3d_plugin.ops.nms import rotated_nms


def _into(out: torch.Tensor, values: torch.Tensor) -> int:
    out.copy_(values.to(out.dtype))
    return 1


def boxes_overlap_bev_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor, ans_overlap: torch.Tensor
                          ) -> int:
    """(N, M) BEV intersection areas into ``ans_overlap``."""
    return _into(ans_overlap, boxes_bev_intersection(boxes_a[:, :7], boxes_b[:, :7]))


def boxes_iou_bev_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor, ans_iou: torch.Tensor) -> int:
    """(N, M) rotated BEV IoU into ``ans_iou``."""
    return _into(ans_iou, boxes_bev_iou(boxes_a[:, :7], boxes_b[:, :7]))


boxes_iou_bev_cpu = boxes_iou_bev_gpu  # the compiled CPU twin has the same contract


def _nms_into(boxes: torch.Tensor, keep: torch.Tensor, thresh: float) -> int:
    scores = torch.arange(len(boxes), 0, -1, dtype=torch.float64)  # already in score order
    kept = rotated_nms(boxes[:, :7], scores, float(thresh))
    keep[:len(kept)] = kept.to(keep.dtype)
    return int(len(kept))


def nms_gpu(boxes: torch.Tensor, keep: torch.Tensor, thresh: float) -> int:
    """Rotated NMS of score-sorted ``boxes``; kept indices into ``keep``, their count returned."""
    return _nms_into(boxes, keep, thresh)


def nms_normal_gpu(boxes: torch.Tensor, keep: torch.Tensor, thresh: float) -> int:
    """NMS of score-sorted ``boxes`` as axis-aligned rectangles (heading ignored)."""
    aligned = boxes[:, :7].clone()
    aligned[:, 6] = 0
    return _nms_into(aligned, keep, thresh)
