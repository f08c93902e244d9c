"""Residual box coding between boxes and anchors, as OpenPCDet's ResidualCoder: centre offsets
normalised by the anchor's BEV diagonal (z by its height), log size ratios, heading difference
(or the difference of cos and sin). Extra columns after the 7 box values are coded as
differences."""
from __future__ import annotations

from typing import List

import torch


class ResidualCoder:
    """Encode ground-truth boxes against anchors for regression and decode predictions back."""

    def __init__(self, code_size: int = 7, encode_angle_by_sincos: bool = False) -> None:
        self.encode_angle_by_sincos = encode_angle_by_sincos
        self.code_size = code_size + 1 if encode_angle_by_sincos else code_size

    def encode(self, boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """(..., 7+C) boxes and anchors -> (..., code_size) regression targets."""
        anchor_size = anchors[..., 3:6].clamp(min=1e-5)
        box_size = boxes[..., 3:6].clamp(min=1e-5)
        diagonal = torch.hypot(anchor_size[..., 0], anchor_size[..., 1])
        xy = (boxes[..., 0:2] - anchors[..., 0:2]) / diagonal[..., None]
        z = (boxes[..., 2:3] - anchors[..., 2:3]) / anchor_size[..., 2:3]
        size = torch.log(box_size / anchor_size)
        heading_box, heading_anchor = boxes[..., 6:7], anchors[..., 6:7]
        if self.encode_angle_by_sincos:
            angle = [torch.cos(heading_box) - torch.cos(heading_anchor),
                     torch.sin(heading_box) - torch.sin(heading_anchor)]
        else:
            angle = [heading_box - heading_anchor]
        extra = boxes[..., 7:] - anchors[..., 7:]
        return torch.cat([xy, z, size, *angle, extra], dim=-1)

    def decode_columns(self, deltas: torch.Tensor, anchors: torch.Tensor) -> List[torch.Tensor]:
        """(..., code_size) deltas and (..., 7+C) anchors -> the 7+C decoded columns, each
        (...,) and contiguous: one copy of each input to columns first, as elementwise work on
        strided columns is several times slower on a CPU (the same arithmetic per element)."""
        d = deltas.movedim(-1, 0).contiguous()
        a = anchors.movedim(-1, 0).contiguous()
        anchor_size = a[3:6].clamp(min=1e-5)
        diagonal = torch.hypot(anchor_size[0], anchor_size[1])
        x = d[0] * diagonal + a[0]
        y = d[1] * diagonal + a[1]
        z = d[2] * anchor_size[2] + a[2]
        size = torch.exp(d[3:6]) * anchor_size
        if self.encode_angle_by_sincos:
            heading = torch.atan2(d[7] + torch.sin(a[6]), d[6] + torch.cos(a[6]))
            extra_deltas = d[8:]
        else:
            heading = d[6] + a[6]
            extra_deltas = d[7:]
        extra = extra_deltas + a[7:]
        return [x, y, z, *size.unbind(0), heading, *extra.unbind(0)]

    def decode(self, deltas: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """(..., code_size) deltas and (..., 7+C) anchors -> (..., 7+C) boxes."""
        return torch.stack(self.decode_columns(deltas, anchors), dim=-1)
