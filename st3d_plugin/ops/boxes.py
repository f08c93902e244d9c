"""Box geometry in torch (device and dtype of the input): BEV corners and point-in-box masks.

The numpy twins for torch-free layers live in :mod:`st3d_plugin.ops.box_np`.
"""
from __future__ import annotations

import torch


def rotate_xy(x: torch.Tensor, y: torch.Tensor, angle: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate coordinates counter-clockwise by ``angle`` (broadcast)."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    return x * cos - y * sin, x * sin + y * cos


def boxes_to_corners_bev(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 7) boxes -> (..., 4, 2) BEV corners, counter-clockwise from (+dx/2, +dy/2)."""
    signs = boxes.new_tensor([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    local_x = signs[:, 0] * boxes[..., 3:4]
    local_y = signs[:, 1] * boxes[..., 4:5]
    x, y = rotate_xy(local_x, local_y, boxes[..., 6:7])
    return torch.stack([x + boxes[..., 0:1], y + boxes[..., 1:2]], dim=-1)


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, margin: float = 0.0
                    ) -> torch.Tensor:
    """(M, N) bool: point n lies in box m. Like OpenPCDet's points_in_boxes_cpu: strict inside in
    x-y (widened by ``margin`` metres, as pcdet's kernels do), inclusive in z. ``points`` may
    carry extra columns after x, y, z."""
    offset = points[None, :, :3] - boxes[:, None, :3]  # (M, N, 3)
    local_x, local_y = rotate_xy(offset[..., 0], offset[..., 1], -boxes[:, 6:7])
    half = boxes[:, None, 3:6] / 2
    return ((local_x.abs() < half[..., 0] + margin) & (local_y.abs() < half[..., 1] + margin)
            & (offset[..., 2].abs() <= half[..., 2]))
