"""Shapes and keys through the whole PointPillars chain; anchors; state_dict round trip."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models_synthetic import one_torch_thread  # noqa: F401 (fixture)
from models_synthetic import (CONFIG, TINY_RANGE, TINY_VOXEL, synthetic_batch, tiny_config,
                              tiny_dataset)
from st3d_plugin.config import load_config
from st3d_plugin.models.build import build_detector

GT = np.array([[12.0, 2.0, -0.9, 3.9, 1.6, 1.5, 0.3, 1.0]], np.float32)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture()
def batch():
    return synthetic_batch([GT, np.zeros((0, 8), np.float32)], np.random.default_rng(0))


@pytest.mark.parametrize("iou_branch", [False, True])
def test_forward_adds_openpcdet_keys_with_expected_shapes(batch, iou_branch):
    torch.manual_seed(0)
    model = build_detector(tiny_config(iou_branch).MODEL, 1, tiny_dataset())
    model.train()
    num_voxels = batch["voxels"].shape[0]
    out = model(dict(batch))
    # grid 80 x 80 pillars, backbone output stride 2 -> 40 x 40, 2 anchors per location
    assert out["pillar_features"].shape == (num_voxels, 32)
    assert out["spatial_features"].shape == (2, 32, 80, 80)
    assert out["spatial_features_2d"].shape == (2, 64, 40, 40)
    assert out["spatial_features_stride"] == 1 and out["spatial_features_2d_stride"] == 2
    assert out["cls_preds"].shape == (2, 40, 40, 2)
    assert out["box_preds"].shape == (2, 40, 40, 14)
    assert out["dir_cls_preds"].shape == (2, 40, 40, 4)
    assert out["batch_cls_preds"].shape == (2, 3200, 1)
    # decoded only in eval mode (OpenPCDet's one-stage heads skip it in training too)
    assert "batch_box_preds" not in out
    assert model.dense_head.decode(out, torch.arange(3200)).shape == (2, 3200, 7)
    assert out["cls_preds_normalized"] is False
    assert ("batch_iou_preds" in out) == iou_branch
    if iou_branch:
        assert out["iou_preds"].shape == (2, 40, 40, 2)
        assert out["batch_iou_preds"].shape == (2, 3200)
    model.eval()
    evaluated = model(dict(batch))
    # every anchor decoded without a gather is the same as naming them all
    assert torch.equal(evaluated["batch_box_preds"],
                       model.dense_head.decode(evaluated, torch.arange(3200)))
    with torch.no_grad():
        decoded = model(dict(batch))["batch_box_preds"]
    assert decoded.shape == (2, 3200, 7)
    model.train()
    losses = model.losses(out)
    expected = {"loss_cls", "loss_box", "loss_dir"} | ({"loss_iou"} if iou_branch else set())
    assert set(losses) == expected
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    assert model.vfe.pfn_layers[0].linear.weight.grad.abs().sum() > 0


def test_batch_records_how_to_map_lidar_xy_to_feature_pixels(batch):
    model = build_detector(tiny_config().MODEL, 1, tiny_dataset())
    out = model(dict(batch))
    pc_range, voxel = out["point_cloud_range"], out["voxel_size"]
    stride = out["spatial_features_2d_stride"]
    assert torch.allclose(pc_range, torch.tensor(TINY_RANGE, dtype=torch.float32))
    assert torch.allclose(voxel, torch.tensor(TINY_VOXEL, dtype=torch.float32))
    # The pillar holding LiDAR (x, y) is non-zero in spatial_features at (y_idx, x_idx).
    coords = batch["voxel_coords"][0]
    x = TINY_RANGE[0] + (coords[3].item() + 0.5) * TINY_VOXEL[0]
    y = TINY_RANGE[1] + (coords[2].item() + 0.5) * TINY_VOXEL[1]
    col = int((x - pc_range[0]) // voxel[0])
    row = int((y - pc_range[1]) // voxel[1])
    assert out["spatial_features"][coords[0], :, row, col].abs().sum() > 0
    assert int((x - pc_range[0]) // (voxel[0] * stride)) == col // 2


def test_anchor_table_follows_head_output_order():
    model = build_detector(tiny_config().MODEL, 1, tiny_dataset())
    anchors = model.dense_head.anchors.view(40, 40, 2, 7)  # (y, x, anchor, 7)
    # align_center False: centres from range min to max inclusive, 39 steps
    step = 25.6 / 39
    assert torch.allclose(anchors[0, 0, 0, :2], torch.tensor([0.0, -12.8]))
    assert torch.allclose(anchors[3, 5, 1, :2], torch.tensor([5 * step, -12.8 + 3 * step]),
                          atol=1e-5)
    assert torch.allclose(anchors[0, 0, :, 6], torch.tensor([0.0, 1.57]))
    assert torch.allclose(anchors[0, 0, 0, 2], torch.tensor(-1.78 + 1.56 / 2))


def test_state_dict_round_trip_gives_identical_outputs(batch, tmp_path):
    torch.manual_seed(0)
    source = build_detector(tiny_config(True).MODEL, 1, tiny_dataset())
    source.train()
    source(dict(batch))  # move the BatchNorm statistics away from their initial values
    path = tmp_path / "model.pth"
    torch.save(source.state_dict(), path)
    torch.manual_seed(1)
    copy = build_detector(tiny_config(True).MODEL, 1, tiny_dataset())
    copy.load_state_dict(torch.load(path, weights_only=True))
    source.eval()
    copy.eval()
    with torch.no_grad():
        a, b = source(dict(batch)), copy(dict(batch))
    for key in ("spatial_features_2d", "batch_cls_preds", "batch_box_preds", "batch_iou_preds"):
        assert torch.equal(a[key], b[key]), key


def test_boxes_decoded_on_demand_equal_the_eager_decoding(batch):
    """With decode_in_eval False an eval forward leaves batch_box_preds out; FrameBoxes then
    gives any rows of a frame, in any order, bit for bit as the eager decoding has them, and
    post_process decodes what it needs itself."""
    torch.manual_seed(0)
    model = build_detector(tiny_config(True).MODEL, 1, tiny_dataset()).eval()
    with torch.no_grad():
        eager = model(dict(batch))
        model.dense_head.decode_in_eval = False
        lazy = model(dict(batch))
    assert "batch_box_preds" not in lazy
    frames = model.dense_head.frame_boxes(lazy)
    assert len(frames) == 2 and frames[0].shape == (3200, 7)
    rows = torch.randperm(3200, generator=torch.Generator().manual_seed(1))[:500]
    for frame, boxes in enumerate(frames):
        assert torch.equal(boxes.index_select(0, rows), eager["batch_box_preds"][frame, rows])
    with pytest.raises(ValueError, match="dim 1"):
        frames[0].index_select(1, rows)
    for ours, theirs in zip(model.post_process(lazy), model.post_process(eager)):
        for key in theirs:
            assert torch.equal(ours[key], theirs[key]), key


def test_shipped_configs_build():
    root = CONFIG.parent
    for name, grid, anchors in [("pointpillar.yaml", (160, 160, 1), 80 * 80 * 2),
                                ("pointpillar_iou.yaml", (160, 160, 1), 80 * 80 * 2),
                                ("pointpillar_kitti_paper.yaml", (432, 496, 1), 216 * 248 * 6)]:
        cfg = load_config(root / name)
        pc_range = np.array(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, float)
        voxel = np.array(cfg.DATA_CONFIG.DATA_PROCESSOR[-1].VOXEL_SIZE, float)
        dataset = tiny_dataset(cfg.CLASS_NAMES)
        dataset.point_cloud_range, dataset.voxel_size = pc_range, voxel
        dataset.grid_size = np.round((pc_range[3:] - pc_range[:3]) / voxel).astype(int)
        assert tuple(dataset.grid_size) == grid
        model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
        assert model.dense_head.anchors.shape == (anchors, 7)
        assert model.dense_head.use_iou_branch == (name == "pointpillar_iou.yaml")
        assert math.isclose(cfg.OPTIMIZATION.LR, 0.003)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(batch):
    torch.manual_seed(0)
    model = build_detector(tiny_config(True).MODEL, 1, tiny_dataset()).eval()
    with torch.no_grad():
        on_cpu = model(dict(batch))
        model.to("cuda")
        cuda_batch = {k: v.cuda() if torch.is_tensor(v) else v for k, v in batch.items()}
        on_cuda = model(dict(cuda_batch))
    for key in ("spatial_features_2d", "batch_cls_preds", "batch_box_preds", "batch_iou_preds"):
        assert torch.allclose(on_cpu[key], on_cuda[key].cpu(), atol=1e-3), key
    model.train()
    out = model(dict(cuda_batch))
    losses = model.losses(out)
    sum(losses.values()).backward()
    assert all(torch.isfinite(v) and v.is_cuda for v in losses.values())
    assert all(p["pred_boxes"].is_cuda for p in model.post_process(out))
