"""Anchor targets as OpenPCDet's AxisAlignedTargetAssigner: anchors and boxes are matched by the
"nearest BEV" IoU (each box turned to its nearer axis, then axis-aligned rectangles compared), as
OpenPCDet does: exact where both boxes lie at 0 or 90 degrees, as anchors do, and an
approximation for turned boxes that costs a small fraction of the exact rotated IoU between
every anchor and every box (which this module computed before, 70 of a step's 850 ms).

Per frame and class: an anchor whose best IoU with a ground-truth box of its class is
>= matched_threshold is positive, < unmatched_threshold is background, in between is ignored,
and each box's best anchor(s) are forced positive. Two additions for self-training:
- ``gt_boxes`` rows with class < 0 are ignore regions of class |c|: an anchor whose best
  overlapping box (IoU > 0) is an ignore region gets neither cls nor box loss;
- rows with class 0 (the all-zero padding of the collate) take no part.
"""
from __future__ import annotations

from typing import Dict

import torch

from st3d_plugin.ops.box_coder import ResidualCoder
from st3d_plugin.ops.iou import nearest_bev_iou

IGNORE = -1  # label of anchors that get no classification loss


class AnchorTargetAssigner:
    """Labels (-1 ignore, 0 background, k class), regression targets, matched gt of anchors."""

    def __init__(self, anchors: torch.Tensor, anchor_classes: torch.Tensor,
                 matched_threshold: torch.Tensor, unmatched_threshold: torch.Tensor,
                 box_coder: ResidualCoder) -> None:
        self.anchors = anchors
        self.anchor_classes = anchor_classes
        self.matched_threshold = matched_threshold
        self.unmatched_threshold = unmatched_threshold
        self.box_coder = box_coder

    def assign(self, gt_boxes: torch.Tensor) -> Dict[str, torch.Tensor]:
        """``gt_boxes`` (B, M, 8) -> box_cls_labels (B, N) long, box_reg_targets (B, N, code),
        box_gt_index (B, N) long: the gt row an anchor was matched to (positives and the
        in-between band of real boxes), -1 otherwise. Vectorised over the batch."""
        batch_size, num_boxes = gt_boxes.shape[:2]
        num_anchors = self.anchors.shape[0]
        device = self.anchors.device
        gt = gt_boxes.to(device=device, dtype=self.anchors.dtype)
        gt_classes = gt[..., 7].round().long()  # (B, M)
        labels = torch.zeros(batch_size, num_anchors, dtype=torch.long, device=device)
        gt_index = torch.full((batch_size, num_anchors), -1, dtype=torch.long, device=device)
        frames = torch.arange(batch_size, device=device)[:, None]
        for cls in torch.unique(gt_classes.abs()[gt_classes != 0]).tolist():
            anchor_idx = torch.nonzero(self.anchor_classes == cls, as_tuple=True)[0]
            if not len(anchor_idx):
                continue
            of_class = gt_classes.abs() == cls  # (B, M)
            iou = nearest_bev_iou(self.anchors[anchor_idx], gt[..., :7].reshape(-1, 7))
            iou = iou.view(-1, batch_size, num_boxes).permute(1, 0, 2)  # (B, Na, M)
            iou = iou * of_class[:, None, :]
            best_iou, best_box = iou.max(dim=2)
            matched_thr = self.matched_threshold[anchor_idx]
            unmatched_thr = self.unmatched_threshold[anchor_idx]
            cls_labels = torch.full_like(best_box, IGNORE)
            cls_labels[best_iou < unmatched_thr] = 0
            cls_labels[best_iou >= matched_thr] = cls
            in_band = best_iou >= unmatched_thr
            # Force each box's best anchor(s) (ties included) onto that box, as OpenPCDet does.
            box_best = iou.max(dim=1, keepdim=True).values  # (B, 1, M)
            forced = (iou == box_best) & (box_best > 0)
            f_frame, f_anchor, f_box = torch.nonzero(forced, as_tuple=True)
            best_box[f_frame, f_anchor] = f_box
            cls_labels[f_frame, f_anchor] = cls
            in_band[f_frame, f_anchor] = True
            is_ignore_box = torch.gather(gt_classes, 1, best_box) < 0
            cls_labels[is_ignore_box & ((best_iou > 0) | in_band)] = IGNORE
            labels[:, anchor_idx] = cls_labels
            gt_index[:, anchor_idx] = torch.where(in_band & ~is_ignore_box, best_box,
                                                  torch.full_like(best_box, -1))
        positive = labels > 0
        targets = self.anchors.new_zeros(batch_size, num_anchors, self.box_coder.code_size)
        if positive.any():
            matched = gt[frames.expand_as(gt_index)[positive], gt_index[positive], :7]
            anchors = self.anchors.unsqueeze(0).expand(batch_size, -1, -1)[positive]
            targets[positive] = self.box_coder.encode(matched, anchors)
        return {"box_cls_labels": labels, "box_reg_targets": targets, "box_gt_index": gt_index}
