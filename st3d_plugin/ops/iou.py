"""Exact rotated IoU of boxes [x, y, z, dx, dy, dz, heading], vectorised in torch.

The BEV intersection of two rectangles is a convex polygon whose vertices are the corners of
each rectangle inside the other plus the crossings of their edges. The candidates (4 + 4 + 16
per pair) are sorted by angle about their centroid and the shoelace formula gives the area;
candidates that do not qualify are replaced by the first sorted vertex, which adds zero area.
Only pairs whose circumscribed circles overlap are evaluated, in chunks, so memory stays
bounded for all-pairs matrices of a few thousand boxes.
"""
from __future__ import annotations

from typing import Tuple

import torch

from st3d_plugin.ops.boxes import boxes_to_corners_bev, rotate_xy

_PAIR_CHUNK = 1 << 16  # pairs per exact-intersection batch (~100 MB of temporaries in float64)
_SLACK_EPS = 16  # slack for points on an edge, in machine epsilons of the coordinates' scale


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _corners_inside(corners: torch.Tensor, boxes: torch.Tensor, tolerance: float
                    ) -> torch.Tensor:
    """(P, 4) bool: each of the (P, 4, 2) corners lies in (or on) the paired box."""
    offset = corners - boxes[:, None, 0:2]
    local_x, local_y = rotate_xy(offset[..., 0], offset[..., 1], -boxes[:, 6:7])
    # rounding of the local coordinates grows with the distance from the origin and the size
    scale = boxes[:, 0:1].abs() + boxes[:, 1:2].abs() + boxes[:, 3:4] + boxes[:, 4:5]
    slack = tolerance * scale
    return ((local_x.abs() <= boxes[:, 3:4] / 2 + slack)
            & (local_y.abs() <= boxes[:, 4:5] / 2 + slack))


def _paired_intersection_chunk(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    tolerance = _SLACK_EPS * torch.finfo(a.dtype).eps
    corners_a, corners_b = boxes_to_corners_bev(a), boxes_to_corners_bev(b)  # (P, 4, 2)
    edges_a = torch.roll(corners_a, -1, dims=1) - corners_a
    edges_b = torch.roll(corners_b, -1, dims=1) - corners_b
    # edge i of a against edge j of b: corners_a[i] + t * edges_a[i] = corners_b[j] + u * edges_b[j]
    start = corners_b[:, None, :, :] - corners_a[:, :, None, :]  # (P, 4, 4, 2)
    ea, eb = edges_a[:, :, None, :], edges_b[:, None, :, :]
    denom = _cross(ea, eb)
    lengths = ea.norm(dim=-1) * eb.norm(dim=-1)
    parallel = denom.abs() <= 1e-9 * lengths
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    t = _cross(start, eb) / safe
    u = _cross(start, ea) / safe
    crossing = (~parallel & (t >= -tolerance) & (t <= 1 + tolerance)
                & (u >= -tolerance) & (u <= 1 + tolerance))
    crossings = corners_a[:, :, None, :] + t[..., None] * ea

    pairs = len(a)
    points = torch.cat([corners_a, corners_b, crossings.reshape(pairs, 16, 2)], dim=1)  # (P, 24, 2)
    valid = torch.cat([_corners_inside(corners_a, b, tolerance),
                       _corners_inside(corners_b, a, tolerance),
                       crossing.reshape(pairs, 16)], dim=1)
    count = valid.sum(dim=1)
    weights = valid.to(points.dtype)[..., None]
    centroid = (points * weights).sum(dim=1) / count.clamp(min=1)[:, None].to(points.dtype)
    relative = points - centroid[:, None, :]
    angle = torch.atan2(relative[..., 1], relative[..., 0])
    angle = torch.where(valid, angle, torch.full_like(angle, float("inf")))
    order = torch.argsort(angle, dim=1)
    relative = torch.gather(relative, 1, order[..., None].expand(-1, -1, 2))
    valid = torch.gather(valid, 1, order)
    relative = torch.where(valid[..., None], relative, relative[:, :1, :])
    area = 0.5 * _cross(relative, torch.roll(relative, -1, dims=1)).sum(dim=1)
    return torch.where(count >= 3, area.clamp(min=0), torch.zeros_like(area))


def bev_circles_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cheap pre-filter on broadcastable boxes: do their circumscribed BEV circles meet?"""
    distance = (a[..., 0:2] - b[..., 0:2]).norm(dim=-1)
    return distance < (torch.hypot(a[..., 3], a[..., 4]) + torch.hypot(b[..., 3], b[..., 4])) / 2


def bev_iou_upper_bound(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cheap bound on broadcastable boxes: their rotated BEV IoU is at most this. Each rectangle
    lies in its axis-aligned bounding box, so their intersection is at most that of the boxes
    (and of either area), and IoU = I / (A + B - I) grows with I."""
    def half_extents(boxes: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        cos, sin = torch.cos(boxes[..., 6]).abs(), torch.sin(boxes[..., 6]).abs()
        dx, dy = boxes[..., 3] / 2, boxes[..., 4] / 2
        return dx * cos + dy * sin, dx * sin + dy * cos

    hxa, hya = half_extents(a)
    hxb, hyb = half_extents(b)
    wx = (torch.minimum(a[..., 0] + hxa, b[..., 0] + hxb)
          - torch.maximum(a[..., 0] - hxa, b[..., 0] - hxb)).clamp(min=0)
    wy = (torch.minimum(a[..., 1] + hya, b[..., 1] + hyb)
          - torch.maximum(a[..., 1] - hya, b[..., 1] - hyb)).clamp(min=0)
    area_a, area_b = a[..., 3] * a[..., 4], b[..., 3] * b[..., 4]
    inter = torch.minimum(wx * wy, torch.minimum(area_a, area_b))
    return _ratio(inter, area_a, area_b)


def paired_bev_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(P,) BEV intersection area of row-paired boxes a[i], b[i], both (P, 7+)."""
    if len(a) != len(b):
        raise ValueError(f"paired boxes need equal counts, got {len(a)} and {len(b)}")
    b = b.to(a.dtype)
    inter = a.new_zeros(len(a))
    near = torch.nonzero(bev_circles_overlap(a, b), as_tuple=True)[0]
    for start in range(0, len(near), _PAIR_CHUNK):
        chunk = near[start:start + _PAIR_CHUNK]
        inter[chunk] = _paired_intersection_chunk(a[chunk, :7], b[chunk, :7])
    return inter


def _height_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Overlap of the z extents of broadcastable boxes (z is the centre)."""
    top = torch.minimum(a[..., 2] + a[..., 5] / 2, b[..., 2] + b[..., 5] / 2)
    bottom = torch.maximum(a[..., 2] - a[..., 5] / 2, b[..., 2] - b[..., 5] / 2)
    return (top - bottom).clamp(min=0)


def _ratio(inter: torch.Tensor, size_a: torch.Tensor, size_b: torch.Tensor) -> torch.Tensor:
    union = size_a + size_b - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(inter.dtype).tiny),
                       torch.zeros_like(inter))


def paired_boxes_bev_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(P,) rotated BEV IoU of row-paired boxes (P, 7)."""
    inter = paired_bev_intersection(a, b)
    b = b.to(a.dtype)
    return _ratio(inter, a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])


def paired_boxes_iou3d(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(P,) rotated 3-D IoU of row-paired boxes (P, 7)."""
    return paired_boxes_bev_and_3d_iou(a, b)[1]


def paired_boxes_bev_and_3d_iou(a: torch.Tensor, b: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(P,) BEV and (P,) 3-D IoU of row-paired boxes from one intersection computation."""
    b = b.to(a.dtype)
    inter = paired_bev_intersection(a, b)
    bev = _ratio(inter, a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])
    inter = inter * _height_overlap(a, b)
    return bev, _ratio(inter, a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def _check_boxes(name: str, boxes: torch.Tensor) -> None:
    if boxes.dim() != 2 or boxes.shape[1] < 7:
        raise ValueError(f"{name} should have shape (N, 7+), got {tuple(boxes.shape)}")


def boxes_bev_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, M) BEV intersection areas; only pairs whose circumscribed circles meet are computed."""
    _check_boxes("a", a)
    _check_boxes("b", b)
    b = b.to(a.dtype)
    rows, cols = torch.nonzero(bev_circles_overlap(a[:, None, :], b[None, :, :]), as_tuple=True)
    inter = a.new_zeros((len(a), len(b)))
    if len(rows):
        inter[rows, cols] = paired_bev_intersection(a[rows], b[cols])
    return inter


def boxes_bev_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, M) exact rotated BEV IoU between boxes a (N, 7) and b (M, 7)."""
    inter = boxes_bev_intersection(a, b)
    b = b.to(a.dtype)
    return _ratio(inter, (a[:, 3] * a[:, 4])[:, None], (b[:, 3] * b[:, 4])[None, :])


def boxes_iou3d(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, M) exact rotated 3-D IoU: BEV intersection times the overlap of the z extents."""
    inter = boxes_bev_intersection(a, b)
    b = b.to(a.dtype)
    inter = inter * _height_overlap(a[:, None, :], b[None, :, :])
    return _ratio(inter, (a[:, 3] * a[:, 4] * a[:, 5])[:, None],
                  (b[:, 3] * b[:, 4] * b[:, 5])[None, :])
