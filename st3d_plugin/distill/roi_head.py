"""The light ROI head a one-stage student carries only while distilling.

What the official code does: its PointPillars config carries ``ROI_HEAD: PillarHead``, built with
``is_loss=False``. It has no parameters and no loss. On the teacher (eval mode, ``mimic`` flag)
it turns dense anchor predictions into ROIs (proposal NMS with the TRAIN config, then
ProposalTargetLayer's 1:1 sampling). Those ROIs are all the mimic loss needs. At test time it
still runs a second NMS whose output nobody reads, so the official student pays for a head it
never uses.

What we do, and why: the ROI *producer* is that parameter-free part, and it lives in
:mod:`st3d_plugin.distill.roi_sampler`, called by the hook on the teacher's output. The
detector's inference path never sees it. This class adds an optional learnable branch on the
student's pooled ROI features: an IoU-confidence logit (target: the raw ROI-gt IoU, the official
``CLS_SCORE_TYPE: raw_roi_iou``) and a residual box refinement in the ROI's canonical frame.
Its losses (``loss_roi_cls``, ``loss_roi_reg``) give the student's BEV features a second-stage
signal inside the same ROIs it mimics. It is off by default (``DISTILL.ROI_HEAD.ENABLED:
False``), because the official runs, and the paper's numbers, train with no ROI-head loss. The
hook owns the head and hands it to the training loop's one optimiser (same lr schedule, gradient
clip and DDP averaging as the student). The head is never registered in the student, so a saved
student is parameter for parameter a plain detector and costs the same at inference.
"""
from __future__ import annotations

import math
from typing import Dict, Sequence, Tuple

import torch
from torch import nn

from st3d_plugin.models.losses import weighted_iou_bce, weighted_smooth_l1
from st3d_plugin.ops.box_coder import ResidualCoder
from st3d_plugin.ops.boxes import rotate_xy

BOX_CODE_SIZE = 7


def canonical_targets(rois: torch.Tensor, gt_boxes: torch.Tensor, coder: ResidualCoder
                      ) -> torch.Tensor:
    """Residual code of (N, 7+) gt in the frame of their (N, 7) ROIs (centre at the origin,
    heading 0), the heading folded into [-pi/2, pi/2) as OpenPCDet's assign_targets does."""
    local_x, local_y = rotate_xy(gt_boxes[:, 0] - rois[:, 0], gt_boxes[:, 1] - rois[:, 1],
                                 -rois[:, 6])
    heading = gt_boxes[:, 6] - rois[:, 6]
    heading = heading - math.pi * torch.floor(heading / math.pi + 0.5)
    local_gt = torch.stack([local_x, local_y, gt_boxes[:, 2] - rois[:, 2], gt_boxes[:, 3],
                            gt_boxes[:, 4], gt_boxes[:, 5], heading], dim=-1)
    anchors = torch.cat([torch.zeros_like(rois[:, :3]), rois[:, 3:6],
                         torch.zeros_like(rois[:, 6:7])], dim=-1)
    return coder.encode(local_gt, anchors)


class LightRoIHead(nn.Module):
    """Shared fully connected layers on flattened (N, C, G, G) pooled features, then an
    IoU-confidence logit (N,) and a 7-value box residual (N, 7)."""

    def __init__(self, input_channels: int, grid_size: int,
                 fc_channels: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Flatten()]
        width = input_channels * grid_size * grid_size
        for channels in fc_channels:
            layers += [nn.Linear(width, int(channels)), nn.ReLU(inplace=True)]
            width = int(channels)
        self.shared = nn.Sequential(*layers)
        self.cls_layer = nn.Linear(width, 1)
        self.reg_layer = nn.Linear(width, BOX_CODE_SIZE)
        self.box_coder = ResidualCoder(BOX_CODE_SIZE)

    def forward(self, pooled: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        shared = self.shared(pooled)
        return self.cls_layer(shared).squeeze(-1), self.reg_layer(shared)

    def loss(self, cls_logits: torch.Tensor, box_residuals: torch.Tensor, rois: torch.Tensor,
             gt_of_rois: torch.Tensor, ious: torch.Tensor, reg_fg_thresh: float
             ) -> Dict[str, torch.Tensor]:
        """Confidence BCE against the IoU, averaged over the N ROIs; smooth-L1 refinement on the
        ROIs with IoU > ``reg_fg_thresh`` (OpenPCDet's reg_valid_mask), averaged over them."""
        count = max(cls_logits.shape[0], 1)
        loss_cls = weighted_iou_bce(cls_logits, ious.clamp(0.0, 1.0),
                                    torch.full_like(ious, 1.0 / count)).sum()
        foreground = (ious > reg_fg_thresh).to(box_residuals.dtype)
        targets = canonical_targets(rois, gt_of_rois, self.box_coder)
        loss_reg = weighted_smooth_l1(box_residuals, targets, foreground,
                                      [1.0] * BOX_CODE_SIZE).sum() / foreground.sum().clamp(min=1.0)
        return {"loss_roi_cls": loss_cls, "loss_roi_reg": loss_reg}
