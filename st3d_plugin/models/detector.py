"""Detector: OpenPCDet's module sequence (vfe -> map_to_bev_module -> backbone_2d -> dense_head)
over the batch dict, each module built from its MODEL entry with the previous module's output size.

It is a thin sequence, not a template: losses come from the dense head, detections from
``post_process``; nothing is cached between ``forward`` and ``losses``.
"""
from __future__ import annotations

from typing import Dict, List, Sequence

import torch
from torch import nn

from st3d_plugin.errors import InputError
# Imported for their registrations.
from st3d_plugin.models import anchor_head, backbone_2d, map_to_bev, vfe  # noqa: F401
from st3d_plugin.models.post_process import post_process
from st3d_plugin.models.registry import BACKBONE_2D, DENSE_HEAD, MAP_TO_BEV, VFE

MODULE_TOPOLOGY = ("vfe", "map_to_bev_module", "backbone_2d", "dense_head")


class Detector(nn.Module):
    """Single-stage BEV detector; ``forward`` adds features and predictions to the batch dict.

    Besides the modules' keys it records ``point_cloud_range`` (6,) and ``voxel_size`` (3,) in the
    batch, so with ``spatial_features_2d_stride`` a consumer maps LiDAR (x, y) to feature pixels:
    u = (x - range[0]) / (voxel_size[0] * stride), v = (y - range[1]) / (voxel_size[1] * stride).
    """

    def __init__(self, model_cfg: Dict, num_class: int, class_names: Sequence[str],
                 grid_size: Sequence[int], point_cloud_range: Sequence[float],
                 voxel_size: Sequence[float], num_point_features: int) -> None:
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = num_class
        pc_range = torch.as_tensor(point_cloud_range, dtype=torch.float32)
        self.register_buffer("point_cloud_range", pc_range, persistent=False)
        self.register_buffer("voxel_size", torch.as_tensor(voxel_size, dtype=torch.float32),
                             persistent=False)
        self.vfe = VFE.get(model_cfg["VFE"]["NAME"])(
            model_cfg["VFE"], num_point_features, voxel_size, point_cloud_range)
        self.map_to_bev_module = MAP_TO_BEV.get(model_cfg["MAP_TO_BEV"]["NAME"])(
            model_cfg["MAP_TO_BEV"], self.vfe.out_channels, grid_size)
        self.backbone_2d = BACKBONE_2D.get(model_cfg["BACKBONE_2D"]["NAME"])(
            model_cfg["BACKBONE_2D"], self.map_to_bev_module.out_channels)
        self.dense_head = DENSE_HEAD.get(model_cfg["DENSE_HEAD"]["NAME"])(
            model_cfg["DENSE_HEAD"], self.backbone_2d.out_channels, num_class, class_names,
            grid_size, point_cloud_range)
        if self.dense_head.feature_map_stride != self.backbone_2d.stride:
            raise InputError(f"ANCHOR_GENERATOR_CONFIG feature_map_stride="
                             f"{self.dense_head.feature_map_stride} should equal the BACKBONE_2D "
                             f"output stride {self.backbone_2d.stride}")

    @property
    def module_list(self) -> List[nn.Module]:
        return [getattr(self, name) for name in MODULE_TOPOLOGY]

    def forward(self, batch: Dict) -> Dict:
        batch["point_cloud_range"] = self.point_cloud_range
        batch["voxel_size"] = self.voxel_size
        for module in self.module_list:
            batch = module(batch)
        return batch

    def losses(self, batch: Dict) -> Dict[str, torch.Tensor]:
        """Named scalar losses (loss_cls, loss_box, loss_dir, loss_iou) of a forwarded batch."""
        return self.dense_head.losses(batch)

    def post_process(self, batch: Dict) -> List[Dict[str, torch.Tensor]]:
        """Per-frame detections of a forwarded batch (see st3d_plugin.models.post_process); a
        training-mode forward, which decodes no boxes, gets them decoded here."""
        if "batch_box_preds" not in batch:
            with torch.no_grad():
                anchors = torch.arange(self.dense_head.anchors.shape[0],
                                       device=self.dense_head.anchors.device)
                batch["batch_box_preds"] = self.dense_head.decode(batch, anchors)
        return post_process(batch, self.model_cfg["POST_PROCESSING"])


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
