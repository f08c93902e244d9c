"""Augmentations: their effect on points and boxes, and exact replay on a subset scan."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from st3d_plugin.data.augmentation import (AugmentationRecord, DataAugmentor, bev_overlap,
                                           transform_objects)
from st3d_plugin.errors import InputError
from st3d_plugin.ops.box_np import points_in_boxes_np

BOXES = np.array([[10.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.4],
                  [20.0, -5.0, -0.8, 0.8, 0.6, 1.7, -1.0],
                  [14.0, -12.0, -1.0, 4.2, 1.8, 1.6, 1.2]])


def scene(seed: int = 0) -> np.ndarray:
    """Points inside each box plus background, (N, 4) float32 with intensity."""
    rng = np.random.default_rng(seed)
    parts = []
    for box in BOXES:
        local = rng.uniform(-0.49, 0.49, size=(200, 3)) * box[3:6]
        c, s = np.cos(box[6]), np.sin(box[6])
        parts.append(np.column_stack([local[:, 0] * c - local[:, 1] * s + box[0],
                                      local[:, 0] * s + local[:, 1] * c + box[1],
                                      local[:, 2] + box[2]]))
    parts.append(np.column_stack([rng.uniform(0, 40, 2000), rng.uniform(-20, 20, 2000),
                                  rng.uniform(-2, 1, 2000)]))
    xyz = np.vstack(parts)
    return np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype(np.float32)


def augment(aug_list, points=None, seed=0, intensity=1.0, movable=None):
    points = scene() if points is None else points
    movable = np.ones(len(BOXES), bool) if movable is None else movable
    return DataAugmentor({"AUG_CONFIG_LIST": aug_list})(
        points, BOXES.copy(), movable, np.random.default_rng(seed), intensity)


def test_flip_along_x_mirrors_y_and_heading():
    points = scene()
    for seed in range(10):
        state = augment([{"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]}], points, seed)
        if state.record.entries:
            break
    assert state.record.entries == [{"op": "world_flip", "axis": "x"}]
    np.testing.assert_array_equal(state.points[:, 1], -points[:, 1])
    np.testing.assert_array_equal(state.points[:, [0, 2, 3]], points[:, [0, 2, 3]])
    np.testing.assert_allclose(state.boxes[:, 1], -BOXES[:, 1])
    np.testing.assert_allclose(state.boxes[:, 6], -BOXES[:, 6])
    # the mirrored boxes hold the mirrored points
    np.testing.assert_array_equal(points_in_boxes_np(state.points, state.boxes),
                                  points_in_boxes_np(points, BOXES))


def test_flip_happens_about_half_the_time():
    flips = [bool(augment([{"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"]}],
                          seed=s).record.entries) for s in range(200)]
    assert 0.6 < np.mean(flips) < 0.9  # at least one of two fair coins: 0.75


def test_rotation_keeps_box_point_membership_and_turns_heading():
    points = scene()
    state = augment([{"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.785, 0.785]}])
    angle = state.record.entries[0]["angle"]
    assert -0.785 <= angle <= 0.785 and angle != 0
    np.testing.assert_allclose(state.boxes[:, 6], BOXES[:, 6] + angle)
    np.testing.assert_allclose(np.hypot(state.points[:, 0], state.points[:, 1]),
                               np.hypot(points[:, 0], points[:, 1]), rtol=1e-5)
    np.testing.assert_allclose(np.arctan2(state.boxes[0, 1], state.boxes[0, 0]),
                               np.arctan2(BOXES[0, 1], BOXES[0, 0]) + angle)
    np.testing.assert_array_equal(points_in_boxes_np(state.points, state.boxes),
                                  points_in_boxes_np(points, BOXES))


def test_scaling_scales_points_and_boxes():
    points = scene()
    state = augment([{"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.1]}])
    scale = state.record.entries[0]["scale"]
    assert 0.9 <= scale <= 1.1
    np.testing.assert_allclose(state.points[:, :3], points[:, :3] * scale, rtol=1e-6)
    np.testing.assert_array_equal(state.points[:, 3], points[:, 3])
    np.testing.assert_allclose(state.boxes[:, :6], BOXES[:, :6] * scale)
    np.testing.assert_allclose(state.boxes[:, 6], BOXES[:, 6])


def test_object_scaling_keeps_bottom_and_moves_only_object_points():
    points = scene()
    state = augment([{"NAME": "random_object_scaling", "SCALE_UNIFORM_NOISE": [0.8, 0.9]}],
                    movable=np.array([True, False, True]))
    entry = state.record.entries[0]
    old, new = np.array(entry["old_boxes"]), np.array(entry["new_boxes"])
    assert len(old) == 2  # the unmovable box 1 is left alone
    ratio = new[:, 3:6] / old[:, 3:6]
    assert ((ratio > 0.8) & (ratio < 0.9)).all()
    np.testing.assert_allclose(ratio, ratio[:, :1].repeat(3, 1))  # uniform per object
    np.testing.assert_allclose(new[:, 2] - new[:, 5] / 2, old[:, 2] - old[:, 5] / 2)
    np.testing.assert_allclose(state.boxes[1], BOXES[1])
    # shrinking removes nothing; object points stay inside their new box, background is unmoved
    assert len(state.points) == len(points)
    inside = points_in_boxes_np(points, BOXES)
    new_inside = points_in_boxes_np(state.points, state.boxes)
    np.testing.assert_array_equal(new_inside[0][inside[0]], True)
    background = ~inside.any(0)
    np.testing.assert_array_equal(state.points[background], points[background])


def test_object_rotation_turns_points_about_the_centre_and_removes_intruders():
    points = scene()
    state = augment([{"NAME": "random_object_rotation", "ROT_UNIFORM_NOISE": [0.3, 0.5],
                      "ROT_PROB": 1.0}])
    entry = state.record.entries[0]
    old, new = np.array(entry["old_boxes"]), np.array(entry["new_boxes"])
    np.testing.assert_allclose(new[:, :6], old[:, :6])
    turn = new[:, 6] - old[:, 6]
    assert ((turn >= 0.3) & (turn <= 0.5)).all()
    kept = state.kept
    inside = points_in_boxes_np(points, BOXES)
    for k in range(len(BOXES)):
        rows = np.flatnonzero(inside[k][kept])
        before = points[kept[rows], :2] - BOXES[k, :2]
        after = state.points[rows, :2] - BOXES[k, :2]
        np.testing.assert_allclose(np.hypot(*after.T), np.hypot(*before.T), rtol=1e-4, atol=1e-4)
        delta = np.arctan2(after[:, 1], after[:, 0]) - np.arctan2(before[:, 1], before[:, 0])
        np.testing.assert_allclose(np.angle(np.exp(1j * delta)), turn[k], atol=1e-4)
    # every point now inside a new box is one of that object's own points
    new_inside = points_in_boxes_np(state.points, state.boxes)
    assert (new_inside <= inside[:, kept]).all()
    assert len(kept) < len(points)  # the turned car swept over some background


def test_conflicting_objects_are_not_moved():
    boxes = np.array([[0.0, 0, 0, 4, 2, 1.5, 0], [0.0, 2.05, 0, 4, 2, 1.5, 0]])
    assert not bev_overlap(boxes[:1], boxes[1:]).any()
    bigger = boxes.copy()
    bigger[:, 3:6] *= 1.2
    assert bev_overlap(bigger[:1], boxes[1:]).all()
    state = DataAugmentor({"AUG_CONFIG_LIST": [
        {"NAME": "random_object_scaling", "SCALE_UNIFORM_NOISE": [1.1, 1.2]}]})(
        np.zeros((0, 4), np.float32), boxes, np.ones(2, bool), np.random.default_rng(0))
    assert state.record.entries == []
    np.testing.assert_array_equal(state.boxes, boxes)


ALL_OPS = [{"NAME": "random_object_scaling", "SCALE_UNIFORM_NOISE": [0.9, 1.1]},
           {"NAME": "random_object_rotation", "ROT_UNIFORM_NOISE": [-0.6, 0.6], "ROT_PROB": 1.0},
           {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"]},
           {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.785, 0.785]},
           {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.95, 1.05]}]


@pytest.mark.parametrize("seed", range(4))
def test_replay_on_subset_scan_matches_full_scan(seed):
    points = scene(seed)
    state = augment(ALL_OPS, points, seed)
    ops = {e["op"] for e in state.record.entries}
    assert {"object_transform", "world_rotation", "world_scaling"} <= ops
    # a pseudo low-beam scan: every third point, in the original order
    subset = np.arange(0, len(points), 3)
    replayed, kept = state.record.replay_indexed(points[subset])
    full_rows = subset[kept]
    position = np.searchsorted(state.kept, full_rows)
    np.testing.assert_array_equal(state.kept[position], full_rows)  # same survivors
    np.testing.assert_array_equal(replayed, state.points[position])  # bit-identical
    assert set(state.kept[np.isin(state.kept, subset)]) == set(full_rows)


def test_record_round_trips_through_plain_types():
    state = augment(ALL_OPS)
    text = json.dumps(state.record.to_list())
    again = AugmentationRecord.from_list(json.loads(text))
    points = scene()
    np.testing.assert_array_equal(again.replay(points), state.record.replay(points))
    np.testing.assert_array_equal(state.record.replay(points), state.points)
    with pytest.raises(InputError, match="unknown op 'shear'"):
        AugmentationRecord.from_list([{"op": "shear"}])


def test_intensity_scales_ranges_around_neutral():
    rotation = [{"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.8, 0.8]}]
    angles = [augment(rotation, seed=s, intensity=0.25).record.entries[0]["angle"]
              for s in range(50)]
    assert max(np.abs(angles)) <= 0.2 and max(np.abs(angles)) > 0.1
    scaling = [{"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.1]}]
    assert augment(scaling, intensity=0.0).record.entries == []  # degenerate range: off


def test_unknown_names_and_keys_are_input_errors():
    with pytest.raises(InputError, match="NAME='random_world_shear'"):
        DataAugmentor({"AUG_CONFIG_LIST": [{"NAME": "random_world_shear"}]})
    with pytest.raises(InputError, match=r"AUG_CONFIG_LIST\[0\]: unknown keys "
                                         r"\['WORLD_ROT_ANGEL'\]; known: \['WORLD_ROT_ANGLE'\]"):
        DataAugmentor({"AUG_CONFIG_LIST": [{"NAME": "random_world_rotation",
                                            "WORLD_ROT_ANGEL": [0, 1]}]})
    with pytest.raises(InputError, match=r"AUG_CONFIG_LIST\[0\]\.ROT_PROB is missing"):
        DataAugmentor({"AUG_CONFIG_LIST": [{"NAME": "random_object_rotation",
                                            "ROT_UNIFORM_NOISE": 0.3}]})
    with pytest.raises(InputError, match=r"DATA_AUGMENTOR: unknown keys \['AUG_LIST'\]"):
        DataAugmentor({"AUG_LIST": []})
    with pytest.raises(InputError, match=r"AUG_CONFIG_LIST=\['random_world_flip'\] should be a "
                                         r"list of augmentation ops, each a mapping with a NAME"):
        DataAugmentor({"AUG_CONFIG_LIST": ["random_world_flip"]})
    with pytest.raises(InputError, match=r"DISABLE_AUG_LIST='gt_sampling' should be a list"):
        DataAugmentor({"DISABLE_AUG_LIST": "gt_sampling"})


ROTATION = {"NAME": "random_object_rotation", "ROT_UNIFORM_NOISE": [-0.3, 0.3], "ROT_PROB": 0.5}


@pytest.mark.parametrize("op, key, value, wanted", [
    (ROTATION, "ROT_PROB", "0.5", r"a number in \[0, 1\]"),  # YAML's quoted number: a string
    (ROTATION, "ROT_PROB", 1.5, r"a number in \[0, 1\]"),
    (ROTATION, "ROT_PROB", True, r"a number in \[0, 1\]"),
    (ROTATION, "NUM_TRY", 0, "an integer >= 1"),
    (ROTATION, "NUM_TRY", 2.5, "an integer >= 1"),
    (ROTATION, "ROT_UNIFORM_NOISE", [0.3, -0.3], "low <= high"),
    (ROTATION, "ROT_UNIFORM_NOISE", -0.3, "or a number v >= 0"),
    ({"NAME": "random_world_rotation"}, "WORLD_ROT_ANGLE", [-45, 45], "radians"),  # degrees
    ({"NAME": "random_world_rotation"}, "WORLD_ROT_ANGLE", "0.78", r"\[low, high\]"),
    ({"NAME": "random_world_scaling"}, "WORLD_SCALE_RANGE", [-0.95, 1.05], "numbers > 0"),
    ({"NAME": "random_world_scaling"}, "WORLD_SCALE_RANGE", [1.05, 0.95], "low <= high"),
    ({"NAME": "random_world_scaling"}, "WORLD_SCALE_RANGE", 1.05, r"\[low, high\]"),
    ({"NAME": "random_object_scaling"}, "SCALE_UNIFORM_NOISE", [0.0, 1.05], "numbers > 0"),
    ({"NAME": "random_world_flip"}, "ALONG_AXIS_LIST", ["z"], r"axes among \['x', 'y'\]"),
    ({"NAME": "random_world_flip"}, "ALONG_AXIS_LIST", "xy", r"axes among \['x', 'y'\]"),
    ({"NAME": "normalize_object_size"}, "SIZE_RES", [0.5, "0.1", 0.1], "three numbers"),
])
def test_op_values_are_checked_when_the_augmentor_is_built(op, key, value, wanted):
    """Each op's keys against its table, when the config is read, not in a loader worker."""
    entry = dict(op, **{key: value})
    flip = {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]}
    with pytest.raises(InputError, match=rf"^DATA_AUGMENTOR\.AUG_CONFIG_LIST\[1\]\.{key}="
                                         rf"{re.escape(repr(value))} should be .*{wanted}"):
        DataAugmentor({"AUG_CONFIG_LIST": [flip, entry]})
    with pytest.raises(InputError, match=rf"\[1\]\.{key}="):  # a disabled op is checked too
        DataAugmentor({"AUG_CONFIG_LIST": [flip, entry], "DISABLE_AUG_LIST": [op["NAME"]]})


def test_defaults_fill_in_and_a_scalar_rotation_range_is_symmetric():
    augmentor = DataAugmentor({"AUG_CONFIG_LIST": [ROTATION, {
        "NAME": "random_world_rotation", "WORLD_ROT_ANGLE": 0.4}]})
    assert augmentor.ops[0] == dict(ROTATION, NUM_TRY=50)
    angles = [augment([augmentor.ops[1]], seed=s).record.entries[0]["angle"] for s in range(50)]
    assert min(angles) < -0.2 and max(angles) > 0.2 and max(np.abs(angles)) <= 0.4


def test_transform_objects_without_boxes_is_identity():
    points = scene()
    out, kept = transform_objects(points, np.zeros((0, 7)), np.zeros((0, 7)))
    np.testing.assert_array_equal(out, points)
    np.testing.assert_array_equal(kept, np.arange(len(points)))
