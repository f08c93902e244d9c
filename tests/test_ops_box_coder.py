"""Residual coder round trip and the known target of a simple case; box geometry helpers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from st3d_plugin.ops.box_coder import ResidualCoder
from st3d_plugin.ops.box_np import boxes_to_corners_np, limit_period, points_in_boxes_np
from st3d_plugin.ops.boxes import boxes_to_corners_bev, points_in_boxes


def random_boxes(seed, n, extra=0):
    rng = np.random.default_rng(seed)
    values = np.column_stack([rng.uniform(-40, 40, (n, 3)), rng.uniform(0.5, 5, (n, 3)),
                              rng.uniform(-np.pi, np.pi, (n, 1 + extra))])
    return torch.from_numpy(values)


@pytest.mark.parametrize("sincos", [False, True])
def test_round_trip(sincos):
    coder = ResidualCoder(encode_angle_by_sincos=sincos)
    assert coder.code_size == (8 if sincos else 7)
    boxes, anchors = random_boxes(0, 30, extra=2), random_boxes(1, 30, extra=2)
    deltas = coder.encode(boxes, anchors)
    assert deltas.shape == (30, coder.code_size + 2)
    decoded = coder.decode(deltas, anchors)
    torch.testing.assert_close(decoded[:, :6], boxes[:, :6])
    torch.testing.assert_close(decoded[:, 7:], boxes[:, 7:])
    wrapped = limit_period(decoded[:, 6] - boxes[:, 6])
    torch.testing.assert_close(wrapped, torch.zeros(30, dtype=torch.float64), atol=1e-9, rtol=0)


def _decode_by_formula(deltas, anchors, sincos):
    """OpenPCDet's ResidualCoder.decode, written on the (..., code_size) rows as it is."""
    size_a = anchors[..., 3:6].clamp(min=1e-5)
    diagonal = torch.hypot(size_a[..., 0], size_a[..., 1])
    xy = deltas[..., 0:2] * diagonal[..., None] + anchors[..., 0:2]
    z = deltas[..., 2:3] * size_a[..., 2:3] + anchors[..., 2:3]
    size = torch.exp(deltas[..., 3:6]) * size_a
    if sincos:
        heading = torch.atan2(deltas[..., 7:8] + torch.sin(anchors[..., 6:7]),
                              deltas[..., 6:7] + torch.cos(anchors[..., 6:7]))
        extra = deltas[..., 8:] + anchors[..., 7:]
    else:
        heading = deltas[..., 6:7] + anchors[..., 6:7]
        extra = deltas[..., 7:] + anchors[..., 7:]
    return torch.cat([xy, z, size, heading, extra], dim=-1)


@pytest.mark.parametrize("sincos", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decode_equals_the_row_formula(sincos, dtype):
    """Decoding column by column (contiguous columns, 2-3x faster) is the same arithmetic per
    element, on broadcast anchors and extra columns: equal to the bit in float32 (the models'
    dtype), within rounding in float64 (where torch's strided and contiguous loops can differ
    in the last bit)."""
    coder = ResidualCoder(encode_angle_by_sincos=sincos)
    generator = torch.Generator().manual_seed(3)
    deltas = torch.randn(3, 500, coder.code_size + 2, generator=generator, dtype=dtype) * 0.3
    anchors = random_boxes(4, 500, extra=2).to(dtype).unsqueeze(0)
    decoded = coder.decode(deltas, anchors)
    assert decoded.shape == (3, 500, 9) and decoded.is_contiguous()
    reference = _decode_by_formula(deltas, anchors, sincos)
    if dtype == torch.float32:
        assert torch.equal(decoded, reference)
    else:
        torch.testing.assert_close(decoded, reference, rtol=1e-15, atol=1e-12)


def test_known_targets():
    anchor = torch.tensor([[0.0, 0.0, -1.0, 3.0, 4.0, 1.5, 0.0]])
    box = torch.tensor([[5.0, -10.0, 0.5, 6.0, 4.0, 1.5, 0.25]])
    deltas = ResidualCoder().encode(box, anchor)[0]
    expected = [1.0, -2.0, 1.0, math.log(2.0), 0.0, 0.0, 0.25]
    torch.testing.assert_close(deltas, torch.tensor(expected))


def test_limit_period():
    values = np.array([-np.pi, 0.0, np.pi, 3 * np.pi / 2, -3 * np.pi / 2])
    np.testing.assert_allclose(limit_period(values), [-np.pi, 0, -np.pi, -np.pi / 2, np.pi / 2])
    np.testing.assert_allclose(limit_period(np.array([0.9 * np.pi]), offset=0, period=np.pi),
                               [0.9 * np.pi])
    torch.testing.assert_close(limit_period(torch.tensor([3 * np.pi / 2])),
                               torch.tensor([-np.pi / 2]))


def test_corners_and_points_in_boxes():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, np.pi / 2]])
    corners = boxes_to_corners_np(box)[0]
    # turned 90 degrees: the 4 m side runs along y
    np.testing.assert_allclose(corners[0], [0.0, 4.0, 2.5], atol=1e-12)
    np.testing.assert_allclose(corners.mean(0), [1, 2, 3], atol=1e-12)
    bev = boxes_to_corners_bev(torch.from_numpy(box))[0].numpy()
    np.testing.assert_allclose(np.sort(bev, axis=0), np.sort(corners[:4, :2], axis=0), atol=1e-12)
    points = np.array([[1, 2, 3], [1, 3.9, 3], [1, 4.1, 3], [1.9, 2, 3], [2.1, 2, 3],
                       [1, 2, 3.6], [1, 2, 2.5]], dtype=np.float64)
    expected = [[True, True, False, True, False, False, True]]
    assert points_in_boxes_np(points, box).tolist() == expected
    assert points_in_boxes(torch.from_numpy(points), torch.from_numpy(box)).tolist() == expected
