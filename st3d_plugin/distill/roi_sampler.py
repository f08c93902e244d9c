"""Which regions the student mimics: the teacher's proposals after NMS, sampled 1:1 fg / bg.

Semantics follow OpenPCDet's ``RoIHeadTemplate.proposal_layer`` and ``ProposalTargetLayer`` as
the official LiDAR Distillation ``PillarHead`` uses them (NMS_PRE_MAXSIZE 9000,
NMS_POST_MAXSIZE 512, NMS_THRESH 0.8; ROI_PER_IMAGE 128, FG_RATIO 0.5, REG_FG_THRESH 0.55,
CLS_BG_THRESH_LO 0.1, HARD_BG_RATIO 0.8, IoU in 3-D against same-class ground truth):

- foreground: IoU >= REG_FG_THRESH (OpenPCDet takes min(REG_FG_THRESH, CLS_FG_THRESH) = 0.55),
  drawn without replacement, at most round(FG_RATIO * ROI_PER_IMAGE);
- background fills the rest, drawn with replacement: HARD_BG_RATIO of it from hard background
  (CLS_BG_THRESH_LO <= IoU < REG_FG_THRESH), the remainder from easy background (IoU < LO);
- a frame with foreground only repeats foreground to ROI_PER_IMAGE, one with background only
  takes all ROI_PER_IMAGE from background.

Two deliberate differences: the zero rows that pad OpenPCDet's 512 NMS slots are not sampled as
"easy background" (they are not proposals), and a frame without any proposal yields no ROI
(``valid`` False) instead of raising. Ground-truth rows with class <= 0 (padding, and the ignore
regions of self-training) are never matched, so they cannot make a positive.

Randomness uses torch's global generator, which the engine checkpoints, so resume is exact.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence, Union

import torch

from st3d_plugin.ops.iou import (bev_circles_overlap, bev_iou_tight_upper_bound,
                                 paired_boxes_iou3d)
from st3d_plugin.ops.nms import LazyBoxes, batched_rotated_nms


_MEET_MARGIN = 2e-3  # m added to a proposal's length and width before testing that it meets a gt


class Proposals(NamedTuple):
    """Per-frame NMS survivors, padded to a fixed count: boxes (B, P, 7), labels (B, P) 1-based,
    valid (B, P) bool."""

    boxes: torch.Tensor
    labels: torch.Tensor
    valid: torch.Tensor


class RoISamples(NamedTuple):
    """Sampled ROIs, fg first: rois (B, R, 7), labels (B, R), ious (B, R) with the matched gt,
    gt_of_rois (B, R, 8) the matched gt box and class, valid (B, R) bool."""

    rois: torch.Tensor
    labels: torch.Tensor
    ious: torch.Tensor
    gt_of_rois: torch.Tensor
    valid: torch.Tensor


@torch.no_grad()
def select_proposals(batch_box_preds: Union[torch.Tensor, Sequence[LazyBoxes]],
                     batch_cls_preds: torch.Tensor, nms_pre_maxsize: int, nms_post_maxsize: int,
                     nms_thresh: float) -> Proposals:
    """Class-agnostic rotated NMS per frame over a detector's decoded (B, A, 7+) boxes, or
    each frame's boxes decoded on demand (LazyBoxes, e.g. a head's FrameBoxes), and (B, A, K)
    class scores (raw or normalised: only their order matters)."""
    batch = batch_cls_preds.shape[0]
    boxes = batch_cls_preds.new_zeros(batch, nms_post_maxsize, 7)
    labels = torch.zeros(batch, nms_post_maxsize, dtype=torch.long, device=boxes.device)
    valid = torch.zeros(batch, nms_post_maxsize, dtype=torch.bool, device=boxes.device)
    scores, classes = batch_cls_preds.max(dim=-1)
    frames = (list(batch_box_preds[..., :7]) if isinstance(batch_box_preds, torch.Tensor)
              else list(batch_box_preds))
    kept = batched_rotated_nms(frames, scores, nms_thresh,
                               pre_max_size=nms_pre_maxsize, post_max_size=nms_post_maxsize)
    for frame, keep in enumerate(kept):
        count = keep.numel()
        boxes[frame, :count] = frames[frame].index_select(0, keep)[:, :7]
        labels[frame, :count] = classes[frame, keep] + 1
        valid[frame, :count] = True
    return Proposals(boxes, labels, valid)


def _draw(candidates: torch.Tensor, count: int) -> torch.Tensor:
    """``count`` draws with replacement, as OpenPCDet samples background."""
    picks = torch.randint(candidates.numel(), (count,), device=candidates.device)
    return candidates[picks]


def _sample_background(hard: torch.Tensor, easy: torch.Tensor, count: int,
                       hard_bg_ratio: float) -> torch.Tensor:
    if hard.numel() == 0:
        return _draw(easy, count)
    if easy.numel() == 0:
        return _draw(hard, count)
    num_hard = min(int(count * hard_bg_ratio), hard.numel())
    return torch.cat([_draw(hard, num_hard), _draw(easy, count - num_hard)])


def subsample_rois(max_overlaps: torch.Tensor, roi_per_image: int, fg_ratio: float,
                   reg_fg_thresh: float, cls_bg_thresh_lo: float,
                   hard_bg_ratio: float) -> torch.Tensor:
    """Indices (roi_per_image,) into the non-empty (N,) ``max_overlaps``, foreground first."""
    fg = torch.nonzero(max_overlaps >= reg_fg_thresh).view(-1)
    easy = torch.nonzero(max_overlaps < cls_bg_thresh_lo).view(-1)
    hard = torch.nonzero((max_overlaps < reg_fg_thresh)
                         & (max_overlaps >= cls_bg_thresh_lo)).view(-1)
    if easy.numel() + hard.numel() == 0:
        return _draw(fg, roi_per_image)
    num_fg = min(int(round(fg_ratio * roi_per_image)), fg.numel())
    fg = fg[torch.randperm(fg.numel(), device=fg.device)[:num_fg]]
    background = _sample_background(hard, easy, roi_per_image - num_fg, hard_bg_ratio)
    return torch.cat([fg, background])


def match_gt(proposals: Proposals, gt_boxes: torch.Tensor, by_class: bool
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Best 3-D IoU of each valid proposal with its frame's (B, M, 7+C+1) gt of class > 0
    (class last, as OpenPCDet) -> ious (B, P), matched gt (B, P, 8) as box + class; a frame
    without such gt gets IoU 0 and a zero row. ``by_class`` compares a proposal only with gt
    of its own label (SAMPLE_ROI_BY_EACH_CLASS).

    One exact IoU call for the whole batch, on the (proposal, gt) pairs whose circumscribed
    circles meet, as :func:`~st3d_plugin.ops.iou.boxes_iou3d` computes a full matrix (the same
    pairs, the same arithmetic per pair)."""
    boxes = proposals.boxes
    gt = torch.cat([gt_boxes[..., :7], gt_boxes[..., -1:]], dim=-1).to(boxes.dtype)  # (B, M, 8)
    batch, count = boxes.shape[:2]
    usable = gt[..., 7] > 0                                                   # (B, M)
    if gt.shape[1] == 0 or not bool(usable.any()):
        return boxes.new_zeros(batch, count), boxes.new_zeros(batch, count, 8)
    near = bev_circles_overlap(boxes[:, :, None, :], gt[:, None, :, :7]) \
        & usable[:, None, :] & proposals.valid[:, :, None]
    frame, row, col = torch.nonzero(near, as_tuple=True)
    # a third of those pairs do not even meet: their IoU is 0, as the exact one gives for
    # boxes a millimetre apart (its edge tolerance is 1e-4 m in float32), so it is left at 0
    grown = torch.cat([boxes[frame, row, :3], boxes[frame, row, 3:5] + _MEET_MARGIN,
                       boxes[frame, row, 5:7]], dim=1)
    meet = torch.nonzero(bev_iou_tight_upper_bound(grown, gt[frame, col, :7]) > 0).view(-1)
    frame, row, col = frame[meet], row[meet], col[meet]
    iou = boxes.new_zeros(near.shape)
    iou[frame, row, col] = paired_boxes_iou3d(boxes[frame, row], gt[frame, col, :7])
    if by_class:
        iou = iou * (proposals.labels[:, :, None] == gt[:, None, :, 7].long())
    # a gt row of class <= 0 is never matched: below any IoU, so a proposal with IoU 0 to
    # every gt takes the first usable one, as the full matrix's max does
    iou = torch.where(usable[:, None, :], iou, torch.full_like(iou, -1.0))
    ious, assignment = iou.max(dim=2)
    matched = torch.gather(gt, 1, assignment[..., None].expand(-1, -1, 8))
    without = ~usable.any(dim=1)  # a frame without gt: IoU 0 and a zero gt row
    if bool(without.any()):
        ious = torch.where(without[:, None], torch.zeros_like(ious), ious)
        matched = torch.where(without[:, None, None], torch.zeros_like(matched), matched)
    return ious, matched


@torch.no_grad()
def sample_rois(proposals: Proposals, gt_boxes: torch.Tensor, roi_per_image: int,
                fg_ratio: float, reg_fg_thresh: float, cls_bg_thresh_lo: float,
                hard_bg_ratio: float, sample_by_each_class: bool) -> RoISamples:
    """``roi_per_image`` ROIs per frame from ``proposals`` against (B, M, 8) ``gt_boxes``
    (extra columns before the class, e.g. velocities, are dropped): :func:`match_gt`, then
    :func:`draw_rois`."""
    all_overlaps, all_matched = match_gt(proposals, gt_boxes, sample_by_each_class)
    return draw_rois(proposals, all_overlaps, all_matched, roi_per_image, fg_ratio,
                     reg_fg_thresh, cls_bg_thresh_lo, hard_bg_ratio)


@torch.no_grad()
def draw_rois(proposals: Proposals, all_overlaps: torch.Tensor, all_matched: torch.Tensor,
              roi_per_image: int, fg_ratio: float, reg_fg_thresh: float,
              cls_bg_thresh_lo: float, hard_bg_ratio: float) -> RoISamples:
    """The random half of :func:`sample_rois`: ``roi_per_image`` ROIs per frame drawn from
    ``proposals`` with their :func:`match_gt` result (``all_overlaps`` (B, P), ``all_matched``
    (B, P, 8)). Apart so that the matching, which draws nothing, can run elsewhere while the
    draws stay in the caller's order on torch's global generator."""
    batch = proposals.boxes.shape[0]
    rois = proposals.boxes.new_zeros(batch, roi_per_image, 7)
    labels = proposals.labels.new_zeros(batch, roi_per_image)
    ious = rois.new_zeros(batch, roi_per_image)
    gt_of_rois = rois.new_zeros(batch, roi_per_image, 8)
    valid = torch.zeros(batch, roi_per_image, dtype=torch.bool, device=rois.device)
    for frame in range(batch):
        mask = proposals.valid[frame]
        if not bool(mask.any()):
            continue
        boxes, box_labels = proposals.boxes[frame][mask], proposals.labels[frame][mask]
        overlaps, matched = all_overlaps[frame][mask], all_matched[frame][mask]
        picks = subsample_rois(overlaps, roi_per_image, fg_ratio, reg_fg_thresh,
                               cls_bg_thresh_lo, hard_bg_ratio)
        rois[frame], labels[frame] = boxes[picks], box_labels[picks]
        ious[frame], gt_of_rois[frame] = overlaps[picks], matched[picks]
        valid[frame] = True
    return RoISamples(rois, labels, ious, gt_of_rois, valid)
