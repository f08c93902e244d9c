"""The target dataset with pseudo labels (ignored boxes included) and SN on a box with points."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from data_layout import CAR, make_layout
from models_synthetic import tiny_config, tiny_dataset
from st3d_plugin.data.augmentation import DataAugmentor
from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.errors import InputError
from st3d_plugin.models.build import build_detector
from st3d_plugin.models.target_assigner import IGNORE
from st3d_plugin.ops.box_np import points_in_boxes_np
from st3d_plugin.selftrain.pseudo_labels import FramePseudoLabels, PseudoLabelBank
from st3d_plugin.selftrain.target_dataset import PseudoLabelSource

CFG = {"DATA_PATH": "unused", "POINT_CLOUD_RANGE": [0, -12.8, -3, 25.6, 12.8, 1],
       "IMAGE_SHAPE": [375, 1242], "FOV_POINTS_ONLY": False,
       "DATA_PROCESSOR": [{"NAME": "mask_points_and_boxes_outside_range",
                           "REMOVE_OUTSIDE_BOXES": True},
                          {"NAME": "transform_points_to_voxels", "VOXEL_SIZE": [0.32, 0.32, 4],
                           "MAX_POINTS_PER_VOXEL": 32,
                           "MAX_NUMBER_OF_VOXELS": {"train": 4000, "test": 4000}}]}
POSITIVE = [12.0, 3.0, -1.0, 4.0, 1.7, 1.5, 0.0]
IGNORED = [20.0, -4.0, -1.0, 4.0, 1.7, 1.5, 0.0]


def bank(frame_ids):
    rows = np.array([POSITIVE + [1, 0.9], IGNORED + [-1, 0.4]], np.float32)
    labels = FramePseudoLabels(rows, rows[:, 8].copy(), np.full(2, np.nan, np.float32),
                               np.zeros(2, np.int64))
    return PseudoLabelBank({frame_id: labels for frame_id in frame_ids})


def test_pseudo_labels_replace_the_label_file_and_keep_ignored_ids(tmp_path):
    dataset = KittiDataset(CFG, ["Car"], training=True, root_path=make_layout(tmp_path))
    np.testing.assert_allclose(dataset[0]["gt_boxes"][:, :7], [CAR], atol=1e-2)  # label file
    dataset.set_label_source(PseudoLabelSource(bank(dataset.frame_ids[1:])))
    sample = dataset[1]
    np.testing.assert_allclose(sample["gt_boxes"], [POSITIVE + [1], IGNORED + [-1]], atol=1e-5)
    assert list(sample["gt_names"]) == ["Car", "Car"]
    with pytest.raises(InputError, match="no pseudo labels for target frame '000000'"):
        dataset[0]
    dataset.set_label_source(None)
    np.testing.assert_allclose(dataset[0]["gt_boxes"][:, :7], [CAR], atol=1e-2)


def test_an_ignored_pseudo_box_is_a_no_loss_region_for_the_detector():
    model = build_detector(tiny_config().MODEL, 1, tiny_dataset())
    gt = torch.tensor([[POSITIVE + [1], IGNORED + [-1]]], dtype=torch.float32)
    labels = model.dense_head.target_assigner.assign(gt)["box_cls_labels"][0]
    anchors = model.dense_head.target_assigner.anchors
    near = lambda box: torch.linalg.norm(anchors[:, :2] - torch.tensor(box[:2]), dim=1) < 0.3
    assert (labels[near(POSITIVE)] == 1).any()  # a positive box makes positives
    assert (labels[near(IGNORED)] == IGNORE).all()  # an ignored one makes no cls / box loss
    assert not (labels == 1)[near(IGNORED)].any()


def test_size_normalisation_grows_the_box_keeps_its_bottom_and_stretches_its_points():
    box = np.array([[10.0, 2.0, -1.0, 4.0, 2.0, 1.6, 0.5]])
    rng = np.random.default_rng(0)
    local = rng.uniform(-0.45, 0.45, size=(200, 3)) * box[0, 3:6]
    c, s = np.cos(0.5), np.sin(0.5)
    inside = np.column_stack([local[:, 0] * c - local[:, 1] * s + 10, local[:, 0] * s
                              + local[:, 1] * c + 2, local[:, 2] - 1])
    far = np.array([[30.0, -5.0, -1.0]])
    points = np.vstack([inside, far])
    augmentor = DataAugmentor({"AUG_CONFIG_LIST": [{"NAME": "normalize_object_size",
                                                    "SIZE_RES": [-0.4, -0.2, 0.2]}]})
    state = augmentor(points, box, np.array([True]), np.random.default_rng(1))
    np.testing.assert_allclose(state.boxes[0], [10, 2, -0.9, 3.6, 1.8, 1.8, 0.5], atol=1e-9)
    bottom = lambda b: b[2] - b[5] / 2
    assert bottom(state.boxes[0]) == pytest.approx(bottom(box[0]))
    assert len(state.points) == len(points)  # nothing else was inside the new box
    moved = state.points[:200]
    new_local = moved - state.boxes[0, :3]
    new_local = np.column_stack([new_local[:, 0] * c + new_local[:, 1] * s,
                                 -new_local[:, 0] * s + new_local[:, 1] * c, new_local[:, 2]])
    np.testing.assert_allclose(new_local, local * [3.6 / 4, 1.8 / 2, 1.8 / 1.6], atol=1e-9)
    assert points_in_boxes_np(moved, state.boxes[:, :7]).all()
    np.testing.assert_array_equal(state.points[200], far[0])
    assert state.record.entries[0]["name"] == "normalize_object_size"


def test_curriculum_widens_a_single_number_range_as_the_augmentor_reads_it():
    from st3d_plugin.selftrain.curriculum import scale_augmentations

    entry = {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": 0.5}
    assert scale_augmentations([entry], 2.0)[0]["WORLD_ROT_ANGLE"] == [-1.0, 1.0]


def test_a_bad_target_config_value_is_named_as_the_targets(tmp_path):
    from st3d_plugin.selftrain.target_dataset import build_target

    root = make_layout(tmp_path / "target", num_frames=2, seed=0)
    cfg = tiny_config().DATA_CONFIG
    cfg.DATA_PATH = str(root)
    cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST = [{"NAME": "random_world_flip",
                                           "ALONG_AXIS_LIST": ["z"]}]
    with pytest.raises(InputError, match=r"DATA_CONFIG_TAR\.DATA_AUGMENTOR"):
        build_target(cfg, ["Car"], 1, 0, 0)
