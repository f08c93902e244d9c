"""Score bands, memory ensembles, memory voting, curriculum schedule, pseudo-label storage."""
import numpy as np
import pytest

from st3d_plugin.errors import InputError
from st3d_plugin.selftrain.curriculum import augmentations_for_epoch, updates_before
from st3d_plugin.selftrain.memory_ensemble import memory_ensemble
from st3d_plugin.selftrain.pseudo_labels import (FramePseudoLabels, PseudoLabelBank, bank_path,
                                                 latest_bank, score_bands, update_epochs)

CAR = [3.9, 1.6, 1.5]


def frame(*rows):
    """rows: (x, y, label, score)."""
    boxes = np.array([[x, y, 0.0, *CAR, 0.0, label, score] for x, y, label, score in rows],
                     dtype=np.float32).reshape(-1, 9)
    return FramePseudoLabels(boxes, boxes[:, 8].copy(), np.full(len(boxes), np.nan, np.float32),
                             np.zeros(len(boxes), np.int64))


def cfg(name, ignore=2, remove=3, voting=True):
    return {"NAME": name, "IOU_THRESH": 0.1,
            "NMS_CONFIG": {"NMS_THRESH": 0.1, "NMS_PRE_MAXSIZE": 512, "NMS_POST_MAXSIZE": 100},
            "MEMORY_VOTING": {"ENABLED": voting, "IGNORE_THRESH": ignore, "RM_THRESH": remove}}


def test_score_bands_drop_negatives_and_mark_ignored():
    boxes = np.tile(np.array([[0, 0, 0, *CAR, 0.0]]), (4, 1))
    out = score_bands(boxes, np.array([1, 1, 1, 1]), np.array([0.1, 0.3, 0.7, 0.2]),
                      score_thresh=[0.6], neg_thresh=[0.2])
    np.testing.assert_array_equal(out.boxes[:, 7], [-1, 1, -1])  # 0.1 dropped, 0.2 kept ignored
    np.testing.assert_allclose(out.boxes[:, 8], [0.3, 0.7, 0.2])
    assert (out.num_positive, out.num_ignored) == (1, 2)
    per_class = score_bands(boxes[:2], np.array([1, 2]), np.array([0.5, 0.5]),
                            score_thresh=[0.4, 0.6], neg_thresh=[0.1, 0.1])
    np.testing.assert_array_equal(per_class.boxes[:, 7], [1, -2])
    with pytest.raises(InputError, match="NEG_THRESH"):
        score_bands(boxes, np.ones(4, int), np.ones(4), score_thresh=[0.2], neg_thresh=[0.5])
    turned = boxes.copy()
    turned[:, 6] = [7.81, -8.08, np.pi, 0.5]
    headings = score_bands(turned, np.ones(4, int), np.ones(4), score_thresh=[0.6],
                           neg_thresh=[0.2]).boxes[:, 6]
    np.testing.assert_allclose(headings, [7.81 - 2 * np.pi, -8.08 + 2 * np.pi, -np.pi, 0.5],
                               atol=1e-5)


@pytest.mark.parametrize("name", ["consistency_ensemble", "bipartite_ensemble", "nms_ensemble"])
def test_ensembles_keep_the_better_box_and_add_new_ones(name):
    old = frame((10, 0, 1, 0.5), (30, 5, 1, 0.9))
    new = frame((10.3, 0, 1, 0.8), (50, -5, 1, 0.7))
    merged = memory_ensemble(old, new, cfg(name))
    xs = sorted(np.round(merged.boxes[:, 0], 1))
    assert xs == [10.3, 30.0, 50.0]  # A replaced by the better-scored A', B kept, C added
    counter = {round(float(x), 1): int(c) for x, c in zip(merged.boxes[:, 0], merged.memory_counter)}
    assert counter[30.0] == 1 and counter[10.3] == 0 and counter[50.0] == 0


@pytest.mark.parametrize("name", ["consistency_ensemble", "bipartite_ensemble", "nms_ensemble"])
def test_memory_voting_ignores_then_removes_unseen_boxes(name):
    labels = frame((10, 0, 1, 0.9), (30, 5, 1, 0.9))
    seen_again = frame((10, 0, 1, 0.6))
    for misses, expected_label in [(1, 1), (2, -1)]:
        labels = memory_ensemble(labels, seen_again, cfg(name))
        kept = labels.boxes[np.isclose(labels.boxes[:, 0], 30)]
        assert len(kept) == 1 and kept[0, 7] == expected_label, misses
    labels = memory_ensemble(labels, seen_again, cfg(name))
    assert not np.isclose(labels.boxes[:, 0], 30).any()  # removed at RM_THRESH = 3
    assert np.isclose(labels.boxes[:, 0], 10).sum() == 1 and labels.memory_counter.max() == 0


def test_bipartite_matches_one_to_one():
    old = frame((10, 0, 1, 0.5), (10.5, 0, 1, 0.6))
    new = frame((10.2, 0, 1, 0.9))
    merged = memory_ensemble(old, new, cfg("bipartite_ensemble", voting=False))
    assert len(merged) == 2 and np.isclose(merged.boxes[:, 8], 0.9).sum() == 1


def test_without_voting_unmatched_boxes_stay_and_empty_predictions_keep_memory():
    old = frame((10, 0, 1, 0.5))
    merged = memory_ensemble(old, frame(), cfg("consistency_ensemble", voting=False))
    assert len(merged) == 1 and merged.boxes[0, 7] == 1
    merged = memory_ensemble(frame(), old, cfg("consistency_ensemble"))
    assert len(merged) == 1
    with pytest.raises(InputError, match="MEMORY_ENSEMBLE.NAME"):
        memory_ensemble(old, old, {"NAME": "vote_harder"})


def test_update_schedule_and_curriculum():
    assert update_epochs(10, [0], 2) == [0, 2, 4, 6, 8]
    assert update_epochs(6, [0, 3], 4) == [0, 3, 4]
    assert updates_before(4, [5, 10]) == 0 and updates_before(5, [5, 10]) == 1
    augs = [{"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.95, 1.05]},
            {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.5, 0.5]},
            {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]}]
    prog = {"ENABLED": True, "UPDATE_AUG": [2, 4], "SCALE": 1.2}
    np.testing.assert_allclose(augmentations_for_epoch(augs, prog, 1)[0]["WORLD_SCALE_RANGE"],
                               [0.95, 1.05])
    at4 = augmentations_for_epoch(augs, prog, 4)
    np.testing.assert_allclose(at4[0]["WORLD_SCALE_RANGE"], [1 - 0.05 * 1.44, 1 + 0.05 * 1.44])
    np.testing.assert_allclose(at4[1]["WORLD_ROT_ANGLE"], [-0.72, 0.72])
    assert at4[2] == augs[2] and augs[0]["WORLD_SCALE_RANGE"] == [0.95, 1.05]
    with pytest.raises(InputError, match="symmetric"):
        augmentations_for_epoch([{"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.0]}],
                                prog, 3)


def test_bank_round_trip_resume_point_and_corrupt_files(tmp_path):
    bank = PseudoLabelBank({"000001": frame((10, 0, 1, 0.9), (20, 0, -1, 0.4)), "000002": frame()})
    bank.save(bank_path(tmp_path, 0))
    bank.save(bank_path(tmp_path, 2))
    assert latest_bank(tmp_path, 1)[0] == 0 and latest_bank(tmp_path, 5)[0] == 2
    assert latest_bank(tmp_path / "none", 5) is None
    back = PseudoLabelBank.load(bank_path(tmp_path, 2))
    np.testing.assert_array_equal(back["000001"].boxes, bank["000001"].boxes)
    assert len(back["000002"]) == 0 and back.counts() == (1, 1)
    truncated = tmp_path / "ps_label_e4.npz"
    truncated.write_bytes(bank_path(tmp_path, 2).read_bytes()[:100])
    with pytest.raises(InputError, match="ps_label_e4.npz: corrupt or truncated"):
        PseudoLabelBank.load(truncated)
    other = tmp_path / "other.npz"
    np.savez(other, boxes=np.zeros((1, 9)))
    with pytest.raises(InputError, match="not a pseudo-label file"):
        PseudoLabelBank.load(other)
    assert not list(tmp_path.glob("*.part"))
