"""``roiaware_pool3d_cuda`` on the CPU: the point-in-box functions pcdet calls on the
PointPillars and SECOND-IoU paths (the augmentor, the database builder, ``prepare_data``),
computed by :func:`st3d_plugin.ops.boxes.points_in_boxes` with each kernel's own margin.

``forward`` / ``backward`` (RoI-aware pooling, Part-A2 only) have no CPU implementation here.
"""
from __future__ import annotations

import torch

from st3d_plugin.integrations.pcdet_cpu.unavailable import unavailable
from st3d_plugin.ops.boxes import points_in_boxes

# the x-y margins of pcdet's kernels (roiaware_pool3d.cpp and roiaware_pool3d_kernel.cu)
CPU_MARGIN = 1e-2
GPU_MARGIN = 1e-5
_POINT_CHUNK = 1 << 15  # points per (boxes x points) mask, to bound memory on full scans


def points_in_boxes_cpu(boxes: torch.Tensor, pts: torch.Tensor, point_indices: torch.Tensor
                        ) -> int:
    """(M, N) 0 / 1 into ``point_indices``: point n inside box m."""
    for start in range(0, pts.shape[0], _POINT_CHUNK):
        chunk = pts[start:start + _POINT_CHUNK]
        point_indices[:, start:start + len(chunk)] = points_in_boxes(
            chunk, boxes, margin=CPU_MARGIN).to(point_indices.dtype)
    return 1


def points_in_boxes_gpu(boxes: torch.Tensor, pts: torch.Tensor, box_idxs_of_pts: torch.Tensor
                        ) -> int:
    """Per frame b, the index of the first box of ``boxes[b]`` (T, 7) holding each point of
    ``pts[b]`` (N, 3), or -1, into ``box_idxs_of_pts`` (B, N)."""
    for b in range(boxes.shape[0]):
        for start in range(0, pts.shape[1], _POINT_CHUNK):
            chunk = pts[b, start:start + _POINT_CHUNK]
            inside = points_in_boxes(chunk, boxes[b], margin=GPU_MARGIN)  # (T, n)
            first = torch.where(inside.any(dim=0), inside.to(torch.uint8).argmax(dim=0),
                                torch.full((len(chunk),), -1, dtype=torch.long))
            box_idxs_of_pts[b, start:start + len(chunk)] = first.to(box_idxs_of_pts.dtype)
    return 1


forward = unavailable("roiaware_pool3d_cuda", "forward", "RoI-aware pooling (Part-A2)")
backward = unavailable("roiaware_pool3d_cuda", "backward", "RoI-aware pooling (Part-A2)")
