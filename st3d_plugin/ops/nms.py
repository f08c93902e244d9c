"""Greedy rotated NMS on the exact BEV IoU, with OpenPCDet's nms_gpu semantics (suppress
IoU > threshold), for one frame (:func:`rotated_nms`) or several at once
(:func:`batched_rotated_nms`).

Boxes are settled in score order, a block at a time and every frame's block together:

1. the pairs whose IoU can exceed the threshold, among the block's boxes and the boxes kept
   before it (a suppressed box suppresses nothing), and their IoU in float64
   (:func:`st3d_plugin.ops.iou.bev_iou_candidates`: a spatial hash of shrunk axis-aligned
   rectangles and an upper bound leave the IoU to compute for few pairs; near but disjoint
   boxes, most pairs of a dense detector's output, are never paired; a pair is skipped only
   when its bound is below ``threshold - _BOUND_SLACK``);
2. a pair within ``_BOUND_SLACK`` of the threshold is decided by the exact IoU the NMS always
   used (:func:`st3d_plugin.ops.iou.paired_boxes_bev_iou`, in the boxes' dtype), so every
   decision is that one's unless its rounding error exceeded 1e-3 (in float32 it stays below
   1e-4: tests/test_ops_iou.py);
3. greedy order on the sparse graph of overlapping pairs: a box is kept when no higher-scored
   kept box overlaps it, resolved for all boxes at once, round by round (each round settles at
   least the highest-scored box still open, usually a whole cluster).

The first block holds 1.5 times ``post_max_size`` boxes (the paper's 9000 -> 512 at 0.8 keeps
its 512th box at rank ~600 on the main job's teacher: the 8200 boxes after the block are never
looked at), later ones grow, and no block is computed after ``post_max_size`` boxes of a frame
are kept. The result is that of greedy NMS over the full IoU matrix.
"""
from __future__ import annotations

from typing import List, Optional, Protocol, Sequence, Union

import numpy as np
import torch

from st3d_plugin.ops.iou import bev_iou_candidates, paired_boxes_bev_iou

_BLOCK = 2048  # most boxes of a frame settled per round (halved while a round has too many pairs)
_MAX_PAIRS = 1 << 22  # pairs the spatial hash may test in one round
_BOUND_SLACK = 1e-3  # IoU margin around the threshold: skipped below, the exact IoU within
_FIXED_POINT_ROUNDS = 64  # then the open boxes are settled one by one


class LazyBoxes(Protocol):
    """A frame's (N, 7+) boxes computed on demand (``models.anchor_head.FrameBoxes``): the NMS
    asks only for the rows it reads."""

    shape: torch.Size

    def index_select(self, dim: int, rows: torch.Tensor) -> torch.Tensor: ...


def _greedy(state: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Greedy NMS on a graph: nodes in score order (index order within a frame), edges
    first -> second (first < second) where the IoU is above the threshold; ``state`` (int8)
    1 for a node already kept, -1 suppressed, 0 open. Returns the kept mask.

    A node is suppressed once a kept node points at it and kept once every node pointing at it
    is suppressed; each round settles at least the lowest open node, and edges that can no
    longer matter (from a suppressed node, or into a settled one) are dropped."""
    state = state.copy()
    count = len(state)
    for _ in range(_FIXED_POINT_ROUNDS):
        live = (state[first] != -1) & (state[second] == 0)
        first, second = first[live], second[live]
        if not len(first):
            break
        hit = np.zeros(count, dtype=bool)
        hit[second[state[first] == 1]] = True
        waiting = np.zeros(count, dtype=bool)
        waiting[second[state[first] == 0]] = True
        open_ = state == 0
        state[open_ & hit] = -1
        state[open_ & ~hit & ~waiting] = 1
    else:  # long chains: the rest in order (edges sorted by their lower end)
        live = (state[first] != -1) & (state[second] == 0)
        first, second = first[live], second[live]
        order = np.argsort(second, kind="stable")
        first, second = first[order], second[order]
        bounds = np.searchsorted(second, np.arange(count + 1))
        for node in np.nonzero(state == 0)[0]:
            sources = first[bounds[node]:bounds[node + 1]]
            state[node] = -1 if (state[sources] == 1).any() else 1
    return state != -1


def _settle(frames: List["_Ranked"], kept: List[np.ndarray], blocks: List[range],
            iou_threshold: float, max_pairs: Optional[int]) -> Optional[List[np.ndarray]]:
    """One round: the kept ranks of each frame's block given the ranks kept before (``kept``);
    ``frames`` hold the frames' boxes by score rank. None when the round would test more than
    ``max_pairs`` pairs."""
    parts, groups, block_mask, ranks = [], [], [], []
    for index, (boxes, before, block) in enumerate(zip(frames, kept, blocks)):
        rows = np.concatenate([before, np.arange(block.start, block.stop)])
        parts.append(boxes.take(rows))
        groups.append(np.full(len(rows), index))
        block_mask.append(np.arange(len(rows)) >= len(before))
        ranks.append(rows)
    boxes = torch.cat(parts)
    in_block = np.concatenate(block_mask)
    found = bev_iou_candidates(boxes, iou_threshold - _BOUND_SLACK, np.concatenate(groups),
                               max_pairs=max_pairs)
    if found is None:
        return None
    needed = np.flatnonzero(in_block[found.second])  # the later box open (kept ones are settled)
    first, second, iou = found.first[needed], found.second[needed], found.iou[needed]
    overlap = iou > iou_threshold
    # within rounding of the threshold, the exact IoU decides, as it always did
    close = np.flatnonzero(np.abs(iou - iou_threshold) <= _BOUND_SLACK)
    if len(close):
        index = [torch.as_tensor(first[close], device=boxes.device),
                 torch.as_tensor(second[close], device=boxes.device)]
        exact = paired_boxes_bev_iou(boxes[index[0]], boxes[index[1]])
        overlap[close] = (exact > iou_threshold).cpu().numpy()
    keep = _greedy(np.where(in_block, 0, 1).astype(np.int8), first[overlap], second[overlap])
    out, start = [], 0
    for rows, block_rows in zip(ranks, block_mask):
        stop = start + len(rows)
        out.append(rows[keep[start:stop] & block_rows])
        start = stop
    return out


def batched_rotated_nms(boxes: Union[torch.Tensor, Sequence[Union[torch.Tensor, LazyBoxes]]],
                        scores: Union[torch.Tensor, Sequence[torch.Tensor]],
                        iou_threshold: float, pre_max_size: Optional[int] = None,
                        post_max_size: Optional[int] = None) -> List[torch.Tensor]:
    """:func:`rotated_nms` of each frame: ``boxes[f]`` (N_f, 7+) and ``scores[f]`` (N_f,), a
    (B, N, 7+) / (B, N) pair of tensors or sequences. A frame's boxes may also be
    :class:`LazyBoxes` (decoded on demand): only the rows a round reads are asked for. One
    list entry per frame, each as :func:`rotated_nms` returns it; the frames' work is
    vectorised together."""
    if len(boxes) != len(scores):
        raise ValueError(f"boxes has {len(boxes)} frames but scores has {len(scores)}")
    for frame_boxes, frame_scores in zip(boxes, scores):
        if frame_boxes.shape[0] != frame_scores.shape[0]:
            raise ValueError(f"boxes has {frame_boxes.shape[0]} rows but scores has "
                             f"{frame_scores.shape[0]}")
    frames = [_Ranked(frame_boxes.detach() if isinstance(frame_boxes, torch.Tensor)
                      else frame_boxes, frame_scores.detach(), pre_max_size)
              for frame_boxes, frame_scores in zip(boxes, scores)]
    limit = None if post_max_size is None else int(post_max_size)
    kept = [np.zeros(0, dtype=np.int64) for _ in frames]
    start = [0] * len(frames)
    # at the paper's 9000 -> 512 and 0.8 a frame keeps its 512th box at rank ~600: a block of
    # 1.5 times the boxes it may keep settles most frames in one round; later blocks grow
    block = _BLOCK if limit is None else max(min(limit + limit // 2, _BLOCK), 16)
    while True:
        active = [f for f, frame in enumerate(frames) if start[f] < frame.count
                  and (limit is None or len(kept[f]) < limit)]
        if not active:
            break
        blocks = [range(start[f], min(start[f] + block, frames[f].count)) for f in active]
        settled = _settle([frames[f] for f in active], [kept[f] for f in active], blocks,
                          iou_threshold, _MAX_PAIRS if block > 1 else None)
        if settled is None:
            block = max(block // 2, 1)
            continue
        for f, new, rows in zip(active, settled, blocks):
            kept[f] = np.concatenate([kept[f], new])
            start[f] = rows.stop
        block = min(2 * block, _BLOCK)
    return [frame.rows(ranks if limit is None else ranks[:limit])
            for frame, ranks in zip(frames, kept)]


def _top_order(scores: torch.Tensor, count: int) -> torch.Tensor:
    """The first ``count`` entries of ``argsort(scores, descending=True, stable=True)``
    without sorting all of them: the scores at or above the ``count``-th largest, sorted
    stably in index order, hold exactly that prefix (ties at the cut included)."""
    if count >= len(scores) or not bool(torch.isfinite(scores).all()):  # NaN: as argsort does
        return torch.argsort(scores, descending=True, stable=True)[:count]
    cut = torch.topk(scores, count, sorted=False).values.min()
    candidates = torch.nonzero(scores >= cut).view(-1)
    return candidates[torch.argsort(scores[candidates], descending=True, stable=True)][:count]


class _Ranked:
    """A frame's boxes in score order (the top ``pre_max_size``, None: all), the order sorted
    as far as the ranks asked for so far (a frame of the paper's 9000 -> 512 reads its first
    768 of 12 800 boxes: a fifth of the time of the full sort) and the boxes gathered on
    demand."""

    def __init__(self, boxes: Union[torch.Tensor, LazyBoxes], scores: torch.Tensor,
                 pre_max_size: Optional[int]) -> None:
        self.boxes, self.scores = boxes, scores
        self.count = len(scores) if pre_max_size is None else min(int(pre_max_size), len(scores))
        self._order = torch.zeros(0, dtype=torch.long, device=scores.device)

    def _order_to(self, stop: int) -> torch.Tensor:
        if len(self._order) < stop:  # at least double: a frame extends its order rarely
            self._order = _top_order(self.scores, min(max(stop, 2 * len(self._order)),
                                                      self.count))
        return self._order

    def rows(self, ranks: np.ndarray) -> torch.Tensor:
        """The rows in ``boxes`` of these ranks (0: the best score)."""
        stop = int(ranks.max()) + 1 if len(ranks) else 0
        return self._order_to(stop).index_select(
            0, torch.as_tensor(ranks, dtype=torch.long, device=self.scores.device))

    def take(self, ranks: np.ndarray) -> torch.Tensor:
        """The boxes of these ranks."""
        return self.boxes.index_select(0, self.rows(ranks))


def rotated_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
                pre_max_size: Optional[int] = None, post_max_size: Optional[int] = None
                ) -> torch.Tensor:
    """Indices into ``boxes`` (N, 7) of the kept boxes, in descending score order (ties: the
    lower index first).

    The top ``pre_max_size`` boxes by score enter; at most ``post_max_size`` are kept. See the
    module's docstring for how only the pairs that can overlap enough are computed exactly;
    the result is that of plain greedy NMS.
    """
    if boxes.shape[0] != scores.shape[0]:
        raise ValueError(f"boxes has {boxes.shape[0]} rows but scores has {scores.shape[0]}")
    return batched_rotated_nms([boxes], [scores], iou_threshold, pre_max_size,
                               post_max_size)[0]
