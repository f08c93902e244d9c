"""Point processor: range masks, shuffle alignment, pillar voxelisation caps and coordinates."""
from __future__ import annotations

import re

import numpy as np
import pytest

from st3d_plugin.data.processor import (DataProcessor, PointFeatureEncoder, boxes_in_range,
                                        points_in_range, points_to_voxels)
from st3d_plugin.errors import InputError

RANGE = np.array([0.0, -4.0, -3.0, 8.0, 4.0, 1.0])
SIZE = np.array([1.0, 1.0, 4.0])


def processor_cfg(max_voxels=100, max_points=4):
    return [{"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True},
            {"NAME": "shuffle_points", "SHUFFLE_ENABLED": {"train": True, "test": False}},
            {"NAME": "transform_points_to_voxels", "VOXEL_SIZE": SIZE.tolist(),
             "MAX_POINTS_PER_VOXEL": max_points,
             "MAX_NUMBER_OF_VOXELS": {"train": max_voxels, "test": max_voxels}}]


def test_voxel_coordinates_counts_and_contents():
    # 3 points in pillar x=0,y=4 (cell centre 0.5, 0.5), 1 point in x=7,y=0, 1 outside in z
    points = np.array([[0.5, 0.5, 0.0, 1], [0.2, 0.9, -2.0, 2], [0.7, 0.1, 0.9, 3],
                       [7.9, -3.9, -3.0, 4], [0.5, 0.5, 1.0, 5]], np.float32)
    voxels, coords, num = points_to_voxels(points, SIZE, RANGE, 4, 100)
    np.testing.assert_array_equal(coords, [[0, 4, 0], [0, 0, 7]])  # [z, y, x], first-seen order
    np.testing.assert_array_equal(num, [3, 1])
    np.testing.assert_array_equal(voxels[0, :3], points[:3])
    np.testing.assert_array_equal(voxels[0, 3], 0)
    np.testing.assert_array_equal(voxels[1, 0], points[3])
    assert voxels.dtype == np.float32 and coords.dtype == np.int32


def test_voxel_caps_keep_first_points_and_first_voxels():
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, -4], [8, 4], size=(2000, 2))
    points = np.column_stack([xy, rng.uniform(-3, 1, 2000), np.arange(2000)]).astype(np.float32)
    voxels, coords, num = points_to_voxels(points, SIZE, RANGE, 5, 10)
    assert voxels.shape == (10, 5, 4) and (num == 5).all()
    cells = np.floor((points[:, :3] - RANGE[:3]) / SIZE).astype(int)[:, ::-1]
    _, first = np.unique(cells @ [64 * 64, 64, 1], return_index=True)
    np.testing.assert_array_equal(coords, cells[np.sort(first)[:10]])
    for v in range(10):
        members = np.flatnonzero((cells == coords[v]).all(1))
        np.testing.assert_array_equal(voxels[v, :, 3], members[:5])  # first five, in order
    full, _, full_num = points_to_voxels(points, SIZE, RANGE, 1000, 1000)
    assert len(full) == 64 and full_num.sum() == 2000


def test_empty_points_give_empty_voxels():
    voxels, coords, num = points_to_voxels(np.zeros((0, 3), np.float32), SIZE, RANGE, 4, 10)
    assert voxels.shape == (0, 4, 3) and coords.shape == (0, 3) and num.shape == (0,)


def test_range_masks():
    points = np.array([[0, 0, 0], [8, 0, 0], [7.99, 3.99, 0.99], [1, 1, -3.01]], np.float32)
    np.testing.assert_array_equal(points_in_range(points, RANGE), [True, False, True, False])
    boxes = np.array([[9.0, 0, 0, 2.2, 1, 1, 0], [9.0, 0, 0, 1.8, 1, 1, 0]])
    np.testing.assert_array_equal(boxes_in_range(boxes, RANGE), [True, False])


def test_processor_keeps_ring_aligned_and_masks_boxes():
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-2, 10, 500), rng.uniform(-5, 5, 500),
                              rng.uniform(-3, 1, 500)]).astype(np.float32)
    sample = {"points": points, "ring": np.arange(500),
              "gt_boxes": np.array([[4.0, 0, 0, 1, 1, 1, 0, 1], [20, 0, 0, 1, 1, 1, 0, 1]]),
              "gt_names": np.array(["Car", "Car"])}
    out = DataProcessor(processor_cfg(max_points=100), RANGE, training=True)(
        sample, np.random.default_rng(0))
    np.testing.assert_array_equal(out["points"], points[out["ring"]])
    assert points_in_range(out["points"], RANGE).all()
    assert len(out["points"]) == points_in_range(points, RANGE).sum()
    assert not (np.diff(out["ring"]) > 0).all()  # shuffled
    assert len(out["gt_boxes"]) == 1 and len(out["gt_names"]) == 1
    assert out["voxel_num_points"].sum() == len(out["points"])
    test = DataProcessor(processor_cfg(), RANGE, training=False)
    kept = test({"points": points, "ring": np.arange(500)}, np.random.default_rng(0))["ring"]
    assert (np.diff(kept) > 0).all()  # no shuffle at test time
    assert test.grid_size.tolist() == [8, 8, 1]


def test_processor_config_errors():
    with pytest.raises(InputError, match="NAME='voxelize'"):
        DataProcessor([{"NAME": "voxelize"}], RANGE, True)
    bad = processor_cfg()
    bad[2] = dict(bad[2], MAX_VOXELS=3)
    with pytest.raises(InputError, match=r"DATA_PROCESSOR\[2\]: unknown keys \['MAX_VOXELS'\]; "
                                         r"known: \['MAX_NUMBER_OF_VOXELS', "):
        DataProcessor(bad, RANGE, True)
    with pytest.raises(InputError, match="DATA_PROCESSOR=.* should be a list of processor steps"):
        DataProcessor({"NAME": "shuffle_points"}, RANGE, True)


@pytest.mark.parametrize("step, key, value, wanted", [
    (2, "VOXEL_SIZE", [0.1, 0.1], r"three numbers > 0"),
    (2, "VOXEL_SIZE", [0.1, 0.0, 4], r"three numbers > 0"),
    (2, "VOXEL_SIZE", [0.1, 0.1, "4"], r"three numbers > 0"),
    (2, "MAX_POINTS_PER_VOXEL", "32", "an integer >= 1"),
    (2, "MAX_POINTS_PER_VOXEL", 32.5, "an integer >= 1"),
    (2, "MAX_POINTS_PER_VOXEL", 0, "an integer >= 1"),
    (0, "REMOVE_OUTSIDE_BOXES", "False", "True or False"),  # a truthy string
])
def test_step_values_are_checked_when_the_processor_is_built(step, key, value, wanted):
    bad = processor_cfg()
    bad[step] = dict(bad[step], **{key: value})
    with pytest.raises(InputError, match=rf"^DATA_PROCESSOR\[{step}\]\.{key}="
                                         rf"{re.escape(repr(value))} should be {wanted}"):
        DataProcessor(bad, RANGE, True)


@pytest.mark.parametrize("step, key, value, message", [
    (2, "MAX_NUMBER_OF_VOXELS", {"train": 100}, r"\[2\]\.MAX_NUMBER_OF_VOXELS\.test is missing"),
    (2, "MAX_NUMBER_OF_VOXELS", {"train": 100, "test": -1},
     r"\[2\]\.MAX_NUMBER_OF_VOXELS\.test=-1 should be an integer >= 1"),
    (2, "MAX_NUMBER_OF_VOXELS", 100, r"\[2\]\.MAX_NUMBER_OF_VOXELS should be a mapping"),
    (1, "SHUFFLE_ENABLED", {"train": "yes", "test": False},
     r"\[1\]\.SHUFFLE_ENABLED\.train='yes' should be True or False"),
    (1, "SHUFFLE_ENABLED", {"train": True, "val": False},
     r"\[1\]\.SHUFFLE_ENABLED: unknown keys \['val'\]"),
    (2, "VOXEL_SIZE", [16.0, 1.0, 4.0], r"\[2\]\.VOXEL_SIZE=\[16.0, 1.0, 4.0\] leaves no cell"),
])
def test_nested_step_values_are_checked(step, key, value, message):
    bad = processor_cfg()
    bad[step] = dict(bad[step], **{key: value})
    with pytest.raises(InputError, match=message):
        DataProcessor(bad, RANGE, False)


def test_feature_encoder_selects_columns():
    points = np.arange(12, dtype=np.float32).reshape(3, 4)
    xyz = PointFeatureEncoder(None)
    assert xyz.num_point_features == 3
    np.testing.assert_array_equal(xyz(points), points[:, :3])
    with_intensity = PointFeatureEncoder({"used_feature_list": ["x", "y", "z", "intensity"]})
    np.testing.assert_array_equal(with_intensity(points), points)
    with pytest.raises(InputError, match="elongation"):
        PointFeatureEncoder({"used_feature_list": ["x", "y", "z", "elongation"]})
    with pytest.raises(InputError, match="start with x, y, z"):
        PointFeatureEncoder({"used_feature_list": ["intensity", "x", "y", "z"]})
    with pytest.raises(InputError, match=r"used_feature_list=\['x', 'y', 'z', 'z'\] should be a "
                                         r"list of distinct column names"):
        PointFeatureEncoder({"used_feature_list": ["x", "y", "z", "z"]})
    with pytest.raises(InputError, match=r"ENCODING: unknown keys \['used_features'\]"):
        PointFeatureEncoder({"used_features": ["x", "y", "z"]})
    with pytest.raises(InputError, match=r"encoding_type='raw' should be one of "
                                         r"\['absolute_coordinates_encoding'\]"):
        PointFeatureEncoder({"encoding_type": "raw"})
