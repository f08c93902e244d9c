"""ST3D's KITTI evaluation's ``rotate_iou_gpu_eval`` on the CPU, by :mod:`st3d_plugin.ops.iou`.

The original is a ``numba.cuda`` kernel; numba's CUDA simulator runs it without a GPU, but at
about 2 ms a box pair in Python threads (80 s for four frames). This module takes its place under
``pcdet.datasets.kitti.kitti_object_eval_python.rotate_iou``, with its contract: ``boxes`` (N, 5)
and ``query_boxes`` (K, 5) rotated rectangles [x, y, dx, dy, angle]; the (N, K) result is, by
``criterion``, IoU (-1), intersection over the query box's area (0), over the box's area (1), or
the intersection area (2). The kernel turns a rectangle's corners clockwise by its angle
(x' = x cos + y sin), which is our heading's counter-clockwise turn by minus that angle.
"""
from __future__ import annotations

import numpy as np
import torch

from st3d_plugin.ops.iou import boxes_bev_intersection


def _as_boxes(rectangles: np.ndarray) -> torch.Tensor:
    """(N, 5) [x, y, dx, dy, angle] -> (N, 7) [x, y, 0, dx, dy, 1, -angle]."""
    rect = torch.from_numpy(np.asarray(rectangles, dtype=np.float64).reshape(-1, 5))
    zeros, ones = torch.zeros(len(rect), 1, dtype=rect.dtype), torch.ones(len(rect), 1,
                                                                             dtype=rect.dtype)
    return torch.cat([rect[:, 0:2], zeros, rect[:, 2:4], ones, -rect[:, 4:5]], dim=1)


def rotate_iou_gpu_eval(boxes: np.ndarray, query_boxes: np.ndarray, criterion: int = -1,
                        device_id: int = 0) -> np.ndarray:
    """(N, K) overlaps of ``boxes`` with ``query_boxes``, in ``boxes``' dtype (``device_id`` is
    the kernel's GPU and ignored)."""
    n, k = len(boxes), len(query_boxes)
    if n == 0 or k == 0:
        return np.zeros((n, k), dtype=np.asarray(boxes).dtype)
    a, b = _as_boxes(boxes), _as_boxes(query_boxes)
    inter = boxes_bev_intersection(a, b).numpy()
    area_box = (a[:, 3] * a[:, 4]).numpy()[:, None]
    area_query = (b[:, 3] * b[:, 4]).numpy()[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        if criterion == -1:
            out = inter / (area_box + area_query - inter)
        elif criterion == 0:
            out = inter / area_query
        elif criterion == 1:
            out = inter / area_box
        else:
            out = inter
    return out.astype(np.float32).astype(np.asarray(boxes).dtype)
