"""AnchorHeadSingle: 1x1 conv class / box / direction (and optional IoU) predictions per anchor.

The IoU branch follows the idea of ST3D's SECOND-IoU: it learns the 3-D IoU of each decoded box
with its matched ground truth (0 for background anchors), so that post-processing can score boxes
by localisation quality (``POST_PROCESSING.NMS_CONFIG.SCORE_TYPE``). Unlike SECOND-IoU's ROI head
it sits on the BEV map, so one single-stage detector serves both.

Everything the losses need comes from the batch dict (no state is kept between forward and losses).
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from st3d_plugin.errors import InputError
from st3d_plugin.models.anchors import AnchorGenerator
from st3d_plugin.models.losses import (add_sin_difference, sigmoid_focal_loss,
                                       weighted_cross_entropy, weighted_iou_bce, weighted_smooth_l1)
from st3d_plugin.models.registry import DENSE_HEAD
from st3d_plugin.models.target_assigner import AnchorTargetAssigner
from st3d_plugin.ops.box_coder import ResidualCoder
from st3d_plugin.ops.box_np import limit_period
from st3d_plugin.ops.iou import paired_boxes_iou3d

_DEFAULT_LOSS_WEIGHTS = {"cls_weight": 1.0, "loc_weight": 2.0, "dir_weight": 0.2,
                         "iou_weight": 1.0, "code_weights": [1.0] * 7}
_TARGET_CFG = "MODEL.DENSE_HEAD.TARGET_ASSIGNER_CONFIG"


def _check_supported(model_cfg: Dict) -> None:
    """Refuse the OpenPCDet options this head does not implement instead of ignoring them."""
    target_cfg = model_cfg.get("TARGET_ASSIGNER_CONFIG", {})
    supported = {"NAME": "AxisAlignedTargetAssigner", "BOX_CODER": "ResidualCoder"}
    for key, value in supported.items():
        if target_cfg.get(key, value) != value:
            raise InputError(f"{_TARGET_CFG}.{key}={target_cfg.get(key)!r} is not supported; "
                             f"use {value!r}")
    if target_cfg.get("MATCH_HEIGHT", False):
        raise InputError(f"{_TARGET_CFG}.MATCH_HEIGHT=True is not supported "
                         "(anchors are matched on BEV IoU)")
    if float(target_cfg.get("POS_FRACTION", -1.0)) >= 0:
        raise InputError(f"{_TARGET_CFG}.POS_FRACTION={target_cfg.get('POS_FRACTION')} "
                         "(anchor sampling) is not supported; use -1")
    if target_cfg.get("NORM_BY_NUM_EXAMPLES", False):
        raise InputError(f"{_TARGET_CFG}.NORM_BY_NUM_EXAMPLES=True is not supported")
    if model_cfg.get("CLASS_AGNOSTIC", False):
        raise InputError("MODEL.DENSE_HEAD.CLASS_AGNOSTIC=True is not supported")
    weights = model_cfg.get("LOSS_CONFIG", {}).get("LOSS_WEIGHTS", {})
    unknown = set(weights) - set(_DEFAULT_LOSS_WEIGHTS)
    if unknown:
        raise InputError(f"MODEL.DENSE_HEAD.LOSS_CONFIG.LOSS_WEIGHTS has unknown keys "
                         f"{sorted(unknown)}; known: {sorted(_DEFAULT_LOSS_WEIGHTS)}")


def _conv1x1(pixels: torch.Tensor, convs: Sequence[nn.Conv2d]) -> Tuple[torch.Tensor, ...]:
    """1x1 convs on the same map as one matrix product, on (B, H, W, C) pixels, giving each
    (B, H, W, out): OpenPCDet's layout after its permute, without the copy. On a CPU that is
    several times faster than separate convs with their few output channels (and one backward
    product instead of four, whose input gradients would then be summed)."""
    weight = torch.cat([conv.weight.flatten(1) for conv in convs])
    bias = torch.cat([conv.bias for conv in convs])
    out = F.linear(pixels, weight, bias)
    return tuple(part.contiguous() for part in
                 torch.split(out, [conv.out_channels for conv in convs], dim=-1))


@DENSE_HEAD.register
class AnchorHeadSingle(nn.Module):
    """Adds cls_preds, box_preds, dir_cls_preds, (iou_preds) as (B, H, W, A*C) maps,
    batch_cls_preds (B, N, K) logits and (batch_iou_preds (B, N) logits); in eval mode also the
    decoded batch_box_preds (B, N, 7) (``decode`` gives any anchors' boxes)."""

    def __init__(self, model_cfg: Dict, in_channels: int, num_class: int,
                 class_names: Sequence[str], grid_size: Sequence[int],
                 point_cloud_range: Sequence[float]) -> None:
        super().__init__()
        _check_supported(model_cfg)
        self.num_class = num_class
        self.box_coder = ResidualCoder(code_size=7)
        generator = AnchorGenerator(point_cloud_range, model_cfg["ANCHOR_GENERATOR_CONFIG"],
                                    class_names)
        self.feature_map_stride = stride = generator.feature_map_stride
        self.feature_map_size = (int(grid_size[0]) // stride, int(grid_size[1]) // stride)
        table = generator.generate(self.feature_map_size)
        self.register_buffer("anchors", table["anchors"], persistent=False)
        self.register_buffer("anchor_classes", table["classes"], persistent=False)
        self.register_buffer("matched_threshold", table["matched_threshold"], persistent=False)
        self.register_buffer("unmatched_threshold", table["unmatched_threshold"], persistent=False)
        self.num_anchors_per_location = generator.num_anchors_per_location
        loss_weights = dict(_DEFAULT_LOSS_WEIGHTS)
        loss_weights.update(model_cfg.get("LOSS_CONFIG", {}).get("LOSS_WEIGHTS", {}))
        if len(loss_weights["code_weights"]) != self.box_coder.code_size:
            raise InputError(f"LOSS_WEIGHTS.code_weights={loss_weights['code_weights']} should "
                             f"have {self.box_coder.code_size} values")
        self.loss_weights = loss_weights
        self.dir_offset = float(model_cfg.get("DIR_OFFSET", 0.0))
        self.dir_limit_offset = float(model_cfg.get("DIR_LIMIT_OFFSET", 0.0))
        self.num_dir_bins = int(model_cfg.get("NUM_DIR_BINS", 2))
        self.use_iou_branch = bool(model_cfg.get("USE_IOU_BRANCH", False))
        a = self.num_anchors_per_location
        self.conv_cls = nn.Conv2d(in_channels, a * num_class, 1)
        self.conv_box = nn.Conv2d(in_channels, a * self.box_coder.code_size, 1)
        self.conv_dir_cls = None
        if model_cfg.get("USE_DIRECTION_CLASSIFIER", False):
            self.conv_dir_cls = nn.Conv2d(in_channels, a * self.num_dir_bins, 1)
        self.conv_iou = nn.Conv2d(in_channels, a, 1) if self.use_iou_branch else None
        prior = 0.01
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - prior) / prior))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=0.001)
        # False: an eval-mode forward leaves batch_box_preds out, for a reader that decodes only
        # the anchors it needs (FrameBoxes; the distillation teacher's NMS reads ~800 of 12 800)
        self.decode_in_eval = True

    @property
    def target_assigner(self) -> AnchorTargetAssigner:
        return AnchorTargetAssigner(self.anchors, self.anchor_classes, self.matched_threshold,
                                    self.unmatched_threshold, self.box_coder)

    def forward(self, batch: Dict) -> Dict:
        features = batch["spatial_features_2d"]
        b, _, h, w = features.shape
        if (w, h) != self.feature_map_size:
            raise InputError(f"spatial_features_2d is {w}x{h} (W x H) but the anchors were laid "
                             f"on {self.feature_map_size[0]}x{self.feature_map_size[1]}: make "
                             "feature_map_stride match the backbone's output stride")
        num = self.anchors.shape[0]
        pixels = features.permute(0, 2, 3, 1)  # (B, H, W, C); a view of channels-last maps
        convs = [c for c in (self.conv_cls, self.conv_box, self.conv_dir_cls, self.conv_iou)
                 if c is not None]
        outputs = iter(_conv1x1(pixels, convs))
        cls_preds, box_preds = next(outputs), next(outputs)
        batch["cls_preds"], batch["box_preds"] = cls_preds, box_preds
        if self.conv_dir_cls is not None:
            batch["dir_cls_preds"] = next(outputs)
        if self.conv_iou is not None:
            iou_preds = next(outputs)
            batch["iou_preds"] = iou_preds
            batch["batch_iou_preds"] = iou_preds.view(b, num)
        batch["batch_cls_preds"] = cls_preds.view(b, num, self.num_class).float()
        batch["cls_preds_normalized"] = False
        if not self.training and self.decode_in_eval:  # training needs only the matched
            batch["batch_box_preds"] = self.decode(batch)  # anchors' boxes (the IoU loss)
        return batch

    def frame_boxes(self, batch: Dict) -> List["FrameBoxes"]:
        """Each frame's boxes of a forwarded ``batch``, decoded on demand (FrameBoxes)."""
        return [FrameBoxes(self, batch, frame) for frame in range(batch["box_preds"].shape[0])]

    def decode(self, batch: Dict, anchor_index: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Boxes (B, len(anchor_index), 7) of the given anchors (None: all of them, without
        a gather), the direction bin applied."""
        b = batch["box_preds"].shape[0]
        num = self.anchors.shape[0]
        deltas, anchors = batch["box_preds"].view(b, num, -1), self.anchors
        if anchor_index is not None:
            deltas, anchors = deltas[:, anchor_index], anchors[anchor_index]
        columns = self.box_coder.decode_columns(deltas, anchors.unsqueeze(0))
        if self.conv_dir_cls is not None:
            dir_logits = batch["dir_cls_preds"].view(b, num, self.num_dir_bins)
            if anchor_index is not None:
                dir_logits = dir_logits[:, anchor_index]
            period = 2 * math.pi / self.num_dir_bins
            heading = limit_period(columns[6] - self.dir_offset, self.dir_limit_offset, period)
            columns[6] = heading + self.dir_offset + period * dir_logits.argmax(dim=-1).to(
                heading.dtype)
        return torch.stack(columns, dim=-1)

    def losses(self, batch: Dict) -> Dict[str, torch.Tensor]:
        """Named loss terms from the predictions and ``gt_boxes`` in ``batch``, normalised as
        OpenPCDet: per frame by its number of positive anchors, then averaged over frames.

        The box and direction terms weigh only positive anchors, so they are computed on those
        rows alone (a few hundred of the B x N anchors): the same sums without the zeros."""
        targets = self.target_assigner.assign(batch["gt_boxes"])
        labels = targets["box_cls_labels"]
        b, num = labels.shape
        w = self.loss_weights
        positives = labels > 0
        num_pos = positives.sum(dim=1, keepdim=True).clamp(min=1).float()
        cls_logits = batch["batch_cls_preds"]
        one_hot = F.one_hot(labels.clamp(min=0), self.num_class + 1)[..., 1:].to(cls_logits.dtype)
        cls_weights = (labels >= 0).float() / num_pos
        loss_cls = sigmoid_focal_loss(cls_logits, one_hot, cls_weights).sum() / b
        frame, anchor = torch.nonzero(positives, as_tuple=True)
        pos_weights = (1.0 / num_pos).squeeze(1).index_select(0, frame)
        deltas = batch["box_preds"].view(b, num, -1)[frame, anchor]
        pred_sin, target_sin = add_sin_difference(deltas, targets["box_reg_targets"][frame, anchor])
        loss_box = weighted_smooth_l1(pred_sin, target_sin, pos_weights, w["code_weights"])
        out = {"loss_cls": loss_cls * w["cls_weight"],
               "loss_box": loss_box.sum() / b * w["loc_weight"]}
        gt_index = targets["box_gt_index"]
        if self.conv_dir_cls is not None:
            heading = batch["gt_boxes"][frame, gt_index[frame, anchor], 6]
            offset_rot = limit_period(heading.to(deltas.dtype) - self.dir_offset, 0.0,
                                      2 * math.pi)
            dir_bins = torch.floor(offset_rot / (2 * math.pi / self.num_dir_bins)).long()
            dir_bins = dir_bins.clamp(min=0, max=self.num_dir_bins - 1)
            dir_logits = batch["dir_cls_preds"].view(b, num, self.num_dir_bins)[frame, anchor]
            loss_dir = weighted_cross_entropy(dir_logits.unsqueeze(0), dir_bins.unsqueeze(0),
                                              pos_weights.unsqueeze(0))
            out["loss_dir"] = loss_dir.sum() / b * w["dir_weight"]
        if self.conv_iou is not None:
            loss_iou = self._iou_loss(batch, labels, gt_index)
            out["loss_iou"] = loss_iou * w["iou_weight"]
        return out

    def _iou_loss(self, batch: Dict, labels: torch.Tensor, gt_index: torch.Tensor
                  ) -> torch.Tensor:
        """BCE to the 3-D IoU of each matched anchor's (detached) decoded box with its gt, and
        to 0 for background anchors; the two sets are normalised separately (per frame) so
        that the many background anchors do not drown the few matched ones."""
        matched = gt_index >= 0
        background = labels == 0
        target = torch.zeros_like(batch["batch_iou_preds"])
        if matched.any():
            anchors = torch.nonzero(matched.any(dim=0), as_tuple=True)[0]  # any frame's
            with torch.no_grad():
                decoded = self.decode(batch, anchors)  # (B, A', 7)
            boxes = decoded[matched[:, anchors]]
            frame, anchor = torch.nonzero(matched, as_tuple=True)
            matched_gt = batch["gt_boxes"][frame, gt_index[frame, anchor], :7].to(boxes.dtype)
            target[matched] = paired_boxes_iou3d(boxes, matched_gt).to(target.dtype)
        weights = (matched.float() / matched.sum(dim=1, keepdim=True).clamp(min=1)
                   + background.float() / background.sum(dim=1, keepdim=True).clamp(min=1))
        loss = weighted_iou_bce(batch["batch_iou_preds"], target, weights)
        return loss.sum() / labels.shape[0]


class FrameBoxes:
    """One frame's decoded boxes (an ``ops.nms.LazyBoxes``), (num_anchors, 7) as
    ``batch_box_preds[frame]`` holds them, computed only for the rows asked for
    (``index_select(0, rows)``, the same values to the bit): a reader of a few hundred of 10^4
    anchors skips decoding the rest."""

    def __init__(self, head: AnchorHeadSingle, batch: Dict, frame: int) -> None:
        self._head = head
        self._batch = {key: batch[key][frame:frame + 1] for key in ("box_preds", "dir_cls_preds")
                       if key in batch}
        self.shape = torch.Size([head.anchors.shape[0], 7])

    def index_select(self, dim: int, rows: torch.Tensor) -> torch.Tensor:
        if dim != 0:
            raise ValueError(f"FrameBoxes selects rows (dim 0), not dim {dim}")
        return self._head.decode(self._batch, rows)[0]
