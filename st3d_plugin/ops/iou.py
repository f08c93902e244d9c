"""Exact rotated IoU of boxes [x, y, z, dx, dy, dz, heading], vectorised in torch.

The BEV intersection of two rectangles is a convex polygon whose vertices are the corners of
each rectangle inside the other plus the crossings of their edges. The candidates (4 + 4 + 16
per pair) are sorted by angle about their centroid and the shoelace formula gives the area;
candidates that do not qualify are replaced by the first sorted vertex, which adds zero area.
Only pairs whose circumscribed circles overlap are evaluated, in chunks, so memory stays
bounded for all-pairs matrices of a few thousand boxes.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Tuple, Union

import numpy as np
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


# -- near pairs without all N^2 of them, and their IoU in float64 (numpy): the NMS's search ---
#
# Per-box columns of (N, 7) float64 boxes, and per-pair columns gathered from them with np.take:
# on a CPU, numpy's gathers and elementwise operations on 10^4 - 10^5 values cost a fraction of
# torch's (whose small operations pay for threading), and the search is that kind of work.

class _Boxes(NamedTuple):
    """Columns of float64 boxes: centre, heading's cos and sin, half sizes, area and the half
    sizes of the axis-aligned bounding box."""

    x: np.ndarray
    y: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    half_x: np.ndarray
    half_y: np.ndarray
    area: np.ndarray
    aabb_x: np.ndarray
    aabb_y: np.ndarray

    @classmethod
    def of(cls, boxes: np.ndarray) -> "_Boxes":
        cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        half_x, half_y = boxes[:, 3] / 2, boxes[:, 4] / 2
        return cls(boxes[:, 0], boxes[:, 1], cos, sin, half_x, half_y, boxes[:, 3] * boxes[:, 4],
                   half_x * np.abs(cos) + half_y * np.abs(sin),
                   half_x * np.abs(sin) + half_y * np.abs(cos))

    def take(self, index: np.ndarray) -> "_Boxes":
        return _Boxes(*(np.take(column, index) for column in self))


def _overlap_np(centre: np.ndarray, half: np.ndarray, half_a: np.ndarray) -> np.ndarray:
    """Length of [centre -+ half] inside [-half_a, half_a]."""
    return np.maximum(np.minimum(half_a, centre + half) - np.maximum(-half_a, centre - half), 0)


def _turn(a: _Boxes, b: _Boxes) -> Tuple[np.ndarray, np.ndarray]:
    """cos and sin of b's heading minus a's."""
    return a.cos * b.cos + a.sin * b.sin, b.sin * a.cos - b.cos * a.sin


def _in_frame_bound(one: _Boxes, other: _Boxes, dx: np.ndarray, dy: np.ndarray,
                    cos_turn: np.ndarray, sin_turn: np.ndarray) -> np.ndarray:
    """Upper bound on the intersection in ``one``'s own frame, where it is axis-aligned:
    that of ``one`` with ``other``'s bounding box there (``dx, dy``: other's centre from one's;
    ``cos_turn, sin_turn``: |cos|, |sin| of the turn between them)."""
    local_x = dx * one.cos + dy * one.sin
    local_y = dy * one.cos - dx * one.sin
    return _overlap_np(local_x, other.half_x * cos_turn + other.half_y * sin_turn, one.half_x) \
        * _overlap_np(local_y, other.half_x * sin_turn + other.half_y * cos_turn, one.half_y)


def _upper_bound_np(a: _Boxes, b: _Boxes) -> np.ndarray:
    """Upper bound on the BEV IoU of paired boxes: the intersection is at most that of their
    axis-aligned bounding boxes (:func:`bev_iou_upper_bound`), of either area, and, in each
    box's own frame (where the box is axis-aligned), that of the box with the other's bounding
    box there. For boxes of nearly the same heading the last two are nearly the intersection,
    wherever they point."""
    dx, dy = b.x - a.x, b.y - a.y
    cos_turn, sin_turn = (np.abs(v) for v in _turn(a, b))
    inter = np.minimum(_overlap_np(dx, b.aabb_x, a.aabb_x) * _overlap_np(dy, b.aabb_y, a.aabb_y),
                       np.minimum(a.area, b.area))
    inter = np.minimum(inter, _in_frame_bound(a, b, dx, dy, cos_turn, sin_turn))
    inter = np.minimum(inter, _in_frame_bound(b, a, -dx, -dy, cos_turn, sin_turn))
    return _ratio_np(inter, a.area, b.area)


def _ratio_np(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    union = area_a + area_b - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _safe(value: np.ndarray) -> np.ndarray:
    """``value`` kept away from 0 (1e-200 with its sign): a division by it stays finite, and
    huge where it should be infinite."""
    return np.where(np.abs(value) < 1e-200, np.where(value < 0, -1e-200, 1e-200), value)


def _intersection_np(a: _Boxes, b: _Boxes) -> np.ndarray:
    """BEV intersection area of paired boxes, exact up to float64 rounding and with no
    tolerances: in a's frame a is [-X, X] x [-Y, Y], and the intersection's height over x,
    L(x) = [min(hi_u, hi_v, Y) - max(lo_u, lo_v, -Y)]+ with [lo, hi] the y-range of b's two
    slabs, is piecewise linear. Its kinks lie at b's corners, where b's side lines cross
    y = +-Y, and at x = +-X, so the midpoint rule between those 14 abscissae integrates it
    exactly."""
    dx, dy = b.x - a.x, b.y - a.y
    centre_x, centre_y = dx * a.cos + dy * a.sin, dy * a.cos - dx * a.sin
    cos_turn, sin_turn = _turn(a, b)
    ux, uy = cos_turn, sin_turn        # b's length axis in a's frame; its width axis: (-uy, ux)
    half_x, half_y = a.half_x[:, None], a.half_y[:, None]
    # abscissae: b's corners, its side lines at y = +-Y, a's sides
    along_u = b.half_x[:, None] * ux[:, None] * np.array([1.0, -1.0, -1.0, 1.0])
    along_v = b.half_y[:, None] * uy[:, None] * np.array([1.0, 1.0, -1.0, -1.0])
    corners = centre_x[:, None] + along_u - along_v
    level = np.array([1.0, -1.0])[None, :] * half_y - centre_y[:, None]  # y - y_b at y = +-Y
    side = np.array([1.0, -1.0])
    along = (b.half_x[:, None, None] * side[None, :, None]
             - level[:, None, :] * uy[:, None, None]) / _safe(ux)[:, None, None]
    across = (b.half_y[:, None, None] * side[None, :, None]
              - level[:, None, :] * ux[:, None, None]) / _safe(-uy)[:, None, None]
    xs = np.concatenate([corners, centre_x[:, None] + along.reshape(-1, 4),
                         centre_x[:, None] + across.reshape(-1, 4), -half_x, half_x], axis=1)
    xs = np.sort(np.clip(xs, -half_x, half_x), axis=1)                 # (P, 14)
    # L is linear between neighbouring abscissae: the midpoint rule is exact there, and it
    # never evaluates L at a kink, where a side nearly parallel to x = const makes L jump
    # within a rounding error (the trapezoid rule would take the wrong side of the jump)
    middle = (xs[:, 1:] + xs[:, :-1]) / 2
    # b's y-range over each midpoint: |<p - c, u>| <= X_b and |<p - c, v>| <= Y_b
    offset = middle - centre_x[:, None]
    uy_, ux_ = _safe(uy)[:, None], _safe(ux)[:, None]
    middle_u = centre_y[:, None] - offset * ux[:, None] / uy_
    reach_u = b.half_x[:, None] / np.abs(uy_)
    middle_v = centre_y[:, None] + offset * uy[:, None] / ux_
    reach_v = b.half_y[:, None] / np.abs(ux_)
    top = np.minimum(np.minimum(middle_u + reach_u, middle_v + reach_v), half_y)
    bottom = np.maximum(np.maximum(middle_u - reach_u, middle_v - reach_v), -half_y)
    height = np.maximum(top - bottom, 0.0)
    return (np.diff(xs, axis=1) * height).sum(axis=1)


def _clipped_iou_np(a: _Boxes, b: _Boxes) -> np.ndarray:
    """BEV IoU of paired boxes from :func:`_intersection_np`."""
    inter = np.clip(_intersection_np(a, b), 0.0, np.minimum(a.area, b.area))
    return _ratio_np(inter, a.area, b.area)


_CELLS_PER_BOX = 64  # a box whose rectangle spans more grid cells is paired by brute force
_GRID_LIMIT = (1 << 20) - 1  # cell indices per axis (keys stay far inside int64)


def _meeting_rectangles(cx: np.ndarray, cy: np.ndarray, rx: np.ndarray, ry: np.ndarray,
                        groups: np.ndarray, max_pairs: Optional[int]
                        ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Pairs (p < q) of rectangles [cx -+ rx] x [cy -+ ry] (rx, ry >= 0) of the same group that
    meet (closed), by a uniform grid: each rectangle enters the cells it covers, and a pair is
    taken only in the cell holding the lower-left corner of its overlap, so exactly once. None
    when there would be more than ``max_pairs`` pairs to test."""
    cell = max(float(np.median(2 * np.maximum(rx, ry))), 1e-3)
    # spans counted in floats first: a diverged detector's boxes (sizes of 1e20 m, centres far
    # off) would overflow integer cell indices; such rectangles are paired by brute force, and
    # the grid is laid from the small ones' corner, its indices clipped to a bounded grid (a
    # monotone clip merges far cells only: every pair that meets is still found, once)
    with np.errstate(over="ignore", invalid="ignore"):  # inf / NaN spans are the big ones
        span = (np.floor((cx + rx) / cell) - np.floor((cx - rx) / cell) + 1) * \
            (np.floor((cy + ry) / cell) - np.floor((cy - ry) / cell) + 1)
    big = ~(span <= _CELLS_PER_BOX)  # NaN or inf spans too
    big_rows = np.flatnonzero(big)
    small = np.flatnonzero(~big)
    x0 = float(np.min(cx[small] - rx[small])) if len(small) else 0.0
    y0 = float(np.min(cy[small] - ry[small])) if len(small) else 0.0

    def index(value: np.ndarray, origin: float) -> np.ndarray:
        return np.clip(np.floor((value - origin) / cell), 0, _GRID_LIMIT).astype(np.int64)

    ix_lo, ix_hi = index(cx - rx, x0), index(cx + rx, x0)
    iy_lo, iy_hi = index(cy - ry, y0), index(cy + ry, y0)
    nx = ix_hi - ix_lo + 1
    covered = nx * (iy_hi - iy_lo + 1)
    # the grid: entries (cell, rectangle) of the small rectangles, sorted by cell
    counts = covered[small]
    box = np.repeat(small, counts)
    within = np.arange(len(box)) - np.repeat(np.cumsum(counts) - counts, counts)
    row_x = nx[box]
    column, row = within % row_x, within // row_x  # the entry's cell from its rectangle's first
    width, height = _GRID_LIMIT + 1, _GRID_LIMIT + 1
    keys = (groups[box] * height + iy_lo[box] + row) * width + ix_lo[box] + column
    # the overlap of two rectangles starts in a cell where one of them starts in x and one
    # (maybe the other) in y: 1 = this rectangle starts in this cell's column, 2 = in its row
    first_in = ((column == 0) | 2 * (row == 0)).astype(np.int8)
    order = np.argsort(keys, kind="stable")
    keys, box, first_in = keys[order], box[order], first_in[order]
    starts = np.flatnonzero(np.concatenate([[True], keys[1:] != keys[:-1]]))
    run_length = np.diff(np.append(starts, len(keys)))
    later = np.repeat(starts + run_length, run_length) - np.arange(len(keys)) - 1
    total = int(later.sum())
    if max_pairs is not None and total + len(big_rows) * len(cx) > max_pairs:
        return None
    first = np.repeat(np.arange(len(keys)), later)
    second = first + 1 + np.arange(total) - np.repeat(np.cumsum(later) - later, later)
    once = np.flatnonzero((first_in[first] | first_in[second]) == 3)
    p, q = box[first[once]], box[second[once]]
    if len(big_rows):  # the big ones against every other rectangle, each pair once
        bp = np.repeat(big_rows, len(cx))
        bq = np.tile(np.arange(len(cx)), len(big_rows))
        pick = (bp != bq) & (groups[bp] == groups[bq]) & (~big[bq] | (bq > bp))
        p, q = np.concatenate([p, bp[pick]]), np.concatenate([q, bq[pick]])
    rects = np.stack([cx, cy, rx, ry], axis=1)
    a, b = np.take(rects, p, axis=0), np.take(rects, q, axis=0)
    meet = np.flatnonzero((np.abs(a[:, 0] - b[:, 0]) <= a[:, 2] + b[:, 2])
                          & (np.abs(a[:, 1] - b[:, 1]) <= a[:, 3] + b[:, 3]))
    p, q = p[meet], q[meet]
    return np.minimum(p, q), np.maximum(p, q)


class Candidates(NamedTuple):
    """Pairs (first < second, int64) of boxes and their BEV IoU in float64 (numpy arrays)."""

    first: np.ndarray
    second: np.ndarray
    iou: np.ndarray


def _as_float64(boxes: Union[torch.Tensor, np.ndarray]) -> np.ndarray:
    if isinstance(boxes, torch.Tensor):
        boxes = boxes.detach().cpu().numpy()
    return np.asarray(boxes[:, :7], dtype=np.float64)


def bev_iou_candidates(boxes: Union[torch.Tensor, np.ndarray], min_iou: float,
                       groups: Optional[np.ndarray] = None, max_pairs: Optional[int] = None
                       ) -> Optional[Candidates]:
    """Every pair (i < j) of (N, 7+) ``boxes`` (of the same ``groups`` entry, when given) whose
    rotated BEV IoU can exceed ``min_iou``, with that IoU in float64 (:func:`paired_bev_iou_np`),
    without computing all N^2 pairs: a superset of the pairs with IoU > ``min_iou``.

    An IoU above t needs an intersection I > k (A + B) with k = t / (1 + t), and I is at most
    wx * wy, the overlap of the boxes' axis-aligned bounding boxes (extents Ex, Ey), with
    wy <= min(Ey_a, Ey_b). So wx > k (A + B) / min(Ey_a, Ey_b) >= m_a + m_b with
    m = k A / Ey, that is |x_a - x_b| < (Ex_a / 2 - m_a) + (Ex_b / 2 - m_b), and the same in y:
    each box only needs to meet the others with its bounding box shrunk by m (by most of it
    at a high threshold: a car's 3.9 x 1.6 m shrinks to 0.43 x 0.18 m at t = 0.8). The shrunk
    rectangles are paired through a uniform grid, the pairs that meet are cut by an upper bound
    (:func:`bev_iou_tight_upper_bound`), and the IoU of the rest is computed. Boxes of zero area,
    or not finite, have IoU 0 with every box and are never paired. None when more than
    ``max_pairs`` pairs would be tested (the caller splits its work).
    """
    boxes = _as_float64(boxes)
    with np.errstate(over="ignore", invalid="ignore"):  # an inf area is not usable (below)
        area = boxes[:, 3] * boxes[:, 4]
    usable = np.flatnonzero(np.isfinite(boxes).all(axis=1) & (area > 0) & np.isfinite(area))
    if len(usable) < 2:
        empty = np.zeros(0, dtype=np.int64)
        return Candidates(empty, empty, np.zeros(0))
    columns = _Boxes.of(boxes[usable])
    group = (np.zeros(len(usable), dtype=np.int64) if groups is None
             else np.unique(np.asarray(groups)[usable], return_inverse=True)[1].reshape(-1))
    t = max(float(min_iou), 0.0)
    k = t / (1 + t)
    margin = 1e-9 * (np.abs(columns.x) + np.abs(columns.y) + columns.aabb_x + columns.aabb_y + 1)
    rx = np.maximum(columns.aabb_x - k * columns.area / (2 * columns.aabb_y), 0) + margin
    ry = np.maximum(columns.aabb_y - k * columns.area / (2 * columns.aabb_x), 0) + margin
    pairs = _meeting_rectangles(columns.x, columns.y, rx, ry, group, max_pairs)
    if pairs is None:
        return None
    p, q = pairs
    # the bound in a's frame first, alone: it leaves few pairs for the rest (t >= 0: a pair of
    # IoU 0 is never a candidate)
    a, b = columns.take(p), columns.take(q)
    dx, dy = b.x - a.x, b.y - a.y
    cos_turn, sin_turn = (np.abs(v) for v in _turn(a, b))
    inter = np.minimum(_in_frame_bound(a, b, dx, dy, cos_turn, sin_turn),
                       np.minimum(a.area, b.area))
    near = np.flatnonzero(_ratio_np(inter, a.area, b.area) > t)
    p, q, a, b = p[near], q[near], a.take(near), b.take(near)
    near = np.flatnonzero(_upper_bound_np(a, b) > t)
    p, q, a, b = p[near], q[near], a.take(near), b.take(near)
    return Candidates(usable[p], usable[q], _clipped_iou_np(a, b))


def bev_iou_tight_upper_bound(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(P,) float64 upper bound on the BEV IoU of row-paired (P, 7+) boxes, at most
    :func:`bev_iou_upper_bound` and, for boxes of nearly the same heading, nearly the IoU."""
    return torch.from_numpy(_upper_bound_np(_Boxes.of(_as_float64(a)), _Boxes.of(_as_float64(b))))


def paired_bev_iou_np(a: Union[torch.Tensor, np.ndarray], b: Union[torch.Tensor, np.ndarray]
                      ) -> np.ndarray:
    """(P,) BEV IoU of row-paired (P, 7+) boxes in float64 numpy (:func:`_intersection_np`):
    the NMS's exact IoU, equal to :func:`paired_boxes_bev_iou` up to rounding (whose error in
    float32 reaches 1e-5 on thin boxes)."""
    a_, b_ = _as_float64(a), _as_float64(b)
    iou = np.zeros(len(a_))
    usable = np.flatnonzero(np.isfinite(a_).all(axis=1) & np.isfinite(b_).all(axis=1)
                            & (a_[:, 3] * a_[:, 4] > 0) & (b_[:, 3] * b_[:, 4] > 0))
    if len(usable):
        iou[usable] = _clipped_iou_np(_Boxes.of(a_[usable]), _Boxes.of(b_[usable]))
    return iou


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
