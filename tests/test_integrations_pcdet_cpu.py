"""The CPU runtime of ``st3d-ld patch --cpu`` without ST3D: the extension functions' in-place
contracts, the KITTI evaluation's rotated IoU by criterion, and :func:`install` (run in a
subprocess, since it changes torch for the whole process). tests/test_st3d_real.py runs them
inside the real ST3D and checks the IoU against ST3D's own kernel."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from st3d_plugin.integrations.pcdet_cpu import iou3d_nms, roiaware_pool3d
from st3d_plugin.integrations.pcdet_cpu.kitti_rotate_iou import rotate_iou_gpu_eval
from st3d_plugin.integrations.pcdet_cpu.unavailable import unavailable_module
from st3d_plugin.errors import InputError
from st3d_plugin.ops.iou import boxes_bev_iou
from st3d_plugin.ops.nms import rotated_nms


def random_boxes(count: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    boxes = torch.rand(count, 7, generator=gen)
    boxes[:, :2] *= 8
    boxes[:, 3:6] = boxes[:, 3:6] * 3 + 0.5
    boxes[:, 6] *= 6.28
    return boxes


def test_iou_functions_fill_their_output_in_place():
    a, b = random_boxes(9, 0), random_boxes(5, 1)
    for function in (iou3d_nms.boxes_iou_bev_gpu, iou3d_nms.boxes_iou_bev_cpu):
        out = torch.zeros(9, 5)
        assert function(a, b, out) == 1
        assert torch.allclose(out, boxes_bev_iou(a, b).float())
    overlap = torch.zeros(9, 5)
    iou3d_nms.boxes_overlap_bev_gpu(a, b, overlap)
    areas = (a[:, 3] * a[:, 4])[:, None] + (b[:, 3] * b[:, 4])[None, :]
    assert torch.allclose(overlap / (areas - overlap), boxes_bev_iou(a, b).float(), atol=1e-5)


def test_nms_keeps_indices_in_score_order_and_returns_their_count():
    boxes = random_boxes(60, 2)
    keep = torch.full((60,), -1, dtype=torch.long)
    count = iou3d_nms.nms_gpu(boxes, keep, 0.1)  # pcdet passes boxes already sorted by score
    expected = rotated_nms(boxes, torch.arange(60, 0, -1).float(), 0.1)
    assert keep[:count].tolist() == expected.tolist() and (keep[count:] == -1).all()
    turned = boxes.clone()
    turned[:, 6] = 0
    keep_normal = torch.zeros(60, dtype=torch.long)
    count = iou3d_nms.nms_normal_gpu(boxes, keep_normal, 0.1)  # the heading is ignored
    assert keep_normal[:count].tolist() == rotated_nms(turned, torch.arange(60, 0, -1).float(),
                                                       0.1).tolist()


def test_points_in_boxes_with_each_kernels_margin():
    box = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    points = torch.tensor([[0.999, 0.0, 0.0], [1.005, 0.0, 0.0], [0.0, 0.0, 1.0],
                           [0.0, 0.0, 1.01], [3.0, 3.0, 0.0]])
    mask = torch.zeros(1, 5, dtype=torch.int)
    roiaware_pool3d.points_in_boxes_cpu(box, points, mask)
    assert mask[0].tolist() == [1, 1, 1, 0, 0]  # the CPU kernel's 1 cm margin in x-y, z inclusive
    index = torch.full((1, 5), -1, dtype=torch.int)
    two = torch.cat([box, box + torch.tensor([[3.0, 3.0, 0, 0, 0, 0, 0]])])[None]
    roiaware_pool3d.points_in_boxes_gpu(two, points[None], index)
    assert index[0].tolist() == [0, -1, 0, -1, 1]  # the first box holding a point, else -1


def test_kitti_rotate_iou_by_criterion():
    # two unit squares overlapping by half, and a 2x1 bar turned by 90 degrees on a 1x2 one
    boxes = np.array([[0.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 2.0, 1.0, np.pi / 2]], np.float32)
    query = np.array([[0.5, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 2.0, 0.0]], np.float32)
    iou = rotate_iou_gpu_eval(boxes, query, -1)
    assert np.allclose(iou[0, 0], 0.5 / 1.5) and np.allclose(iou[1, 1], 1.0, atol=1e-5)
    assert np.allclose(rotate_iou_gpu_eval(boxes, query, 2)[0, 0], 0.5)
    # the square lies inside the bar: 0 divides by the query's area (2), 1 by the box's (1)
    assert np.allclose(rotate_iou_gpu_eval(boxes[:1], query[1:] * [1, 1, 1, 1, 0], 0), 0.5)
    assert np.allclose(rotate_iou_gpu_eval(boxes[:1], query[1:] * [1, 1, 1, 1, 0], 1), 1.0)
    assert rotate_iou_gpu_eval(boxes[:0], query, -1).shape == (0, 2)
    assert rotate_iou_gpu_eval(boxes.astype(np.float64), query, -1).dtype == np.float64


def test_functions_outside_the_cpu_paths_refuse_naming_the_detector():
    module = unavailable_module("pcdet.ops.pointnet2.pointnet2_stack.pointnet2_stack_cuda",
                                "PointNet++ stack ops (PV-RCNN)")
    with pytest.raises(InputError, match=r"pointnet2_stack_cuda.ball_query_wrapper \(PointNet\+\+"
                                         r" stack ops \(PV-RCNN\)\) has no CPU implementation"):
        module.ball_query_wrapper(1, 2)
    with pytest.raises(InputError, match="RoI-aware pooling"):
        roiaware_pool3d.forward()


def test_install_keeps_cuda_calls_on_the_cpu_and_registers_the_extensions():
    script = """
    import collections, sys, torch
    from st3d_plugin.integrations.pcdet_cpu import EXTENSIONS, UNAVAILABLE_EXTENSIONS, install
    install(); install()  # idempotent
    tensor = torch.ones(3).cuda()
    module = torch.nn.Linear(2, 2).cuda()
    buffer = torch.cuda.FloatTensor(torch.Size((2, 3))).zero_()
    assert tensor.device.type == "cpu" and next(module.parameters()).device.type == "cpu"
    assert buffer.shape == (2, 3) and buffer.device.type == "cpu"
    assert all(name in sys.modules for name in list(EXTENSIONS) + list(UNAVAILABLE_EXTENSIONS))
    assert collections.Iterable is collections.abc.Iterable
    import numpy as np
    assert np._core.multiarray.scalar in torch.serialization.get_safe_globals()
    import spconv.pytorch.ops as ops
    assert ops.get_current_stream() == 0
    print("ok")
    """
    if torch.cuda.is_available():
        pytest.skip("install() does nothing where CUDA is available")
    pytest.importorskip("spconv", reason="the CPU runtime needs spconv>=2 (the st3d-cpu extra)")
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(script)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-2000:]
