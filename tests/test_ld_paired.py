"""Paired middle-domain samples: the teacher's scan and the stage's pseudo low-beam scan of each
frame under one augmentation, voxelised separately, online or from an offline folder."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from data_layout import make_layout
from ld_toys import tiny_overrides, write_config
from st3d_plugin.beams.plan import parse_mode
from st3d_plugin.beams.sensor_labeller import SensorLabeller
from st3d_plugin.cli.main import main
from st3d_plugin.config import load_config
from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.data.paired import (TEACHER_KEYS, MiddleDomainDataset, check_offline_folder,
                                     collate_paired)
from st3d_plugin.errors import InputError

AUGMENT = {"AUG_CONFIG_LIST": [
    {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]},
    {"NAME": "random_object_scaling", "SCALE_UNIFORM_NOISE": [0.9, 1.1]},
    {"NAME": "random_object_rotation", "ROT_UNIFORM_NOISE": [-0.3, 0.3], "ROT_PROB": 1.0},
    {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.3, 0.3]},
    {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.95, 1.05]}]}


def rows(points: np.ndarray) -> set:
    return {row.tobytes() for row in np.ascontiguousarray(points, dtype=np.float32)}


@pytest.fixture(scope="module")
def layout(tmp_path_factory) -> Path:
    return make_layout(tmp_path_factory.mktemp("paired") / "kitti", num_frames=4)


@pytest.fixture(scope="module")
def base(layout, tmp_path_factory) -> KittiDataset:
    cfg = load_config(write_config(tmp_path_factory.mktemp("cfg") / "c.yaml",
                                   tiny_overrides(layout)))
    cfg.DATA_CONFIG.DATA_AUGMENTOR = AUGMENT
    return KittiDataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)


def test_student_is_a_bit_identical_subset_of_the_augmented_teacher(base):
    wrapped = MiddleDomainDataset(base, parse_mode("16*", 64))
    moved_objects = 0
    for index in range(len(wrapped)):
        sample = wrapped[index]
        student, teacher = sample["points"], sample["teacher"]["points"]
        ops = [entry["op"] for entry in sample["aug_record"].entries]
        assert "world_rotation" in ops and sample["aug_record"] is sample["teacher"]["aug_record"]
        moved_objects += ops.count("object_transform")
        assert len(student) > 0 and rows(student) <= rows(teacher)
        # 16 of 64 beams (every 4th ring from ring 1), then every 2nd point of each beam
        assert set(np.unique(sample["ring"] % 4)) == {1}
        candidates = (sample["teacher"]["ring"] % 4 == 1).sum()
        assert 0.4 * candidates <= len(student) <= 0.6 * candidates
        np.testing.assert_array_equal(sample["gt_boxes"], sample["teacher"]["gt_boxes"])
        # voxelised separately: the student's pillars hold exactly its own points
        assert sample["voxel_num_points"].sum() == len(student)
        assert sample["teacher"]["voxel_num_points"].sum() > sample["voxel_num_points"].sum()
    assert moved_objects > 0  # the object ops' replay was exercised
    again = wrapped[2]  # deterministic per frame: same pseudo scan, same shuffle
    first = wrapped[2]
    np.testing.assert_array_equal(again["points"], first["points"])


def test_teacher_stage_gives_the_teacher_its_own_pseudo_scan(base):
    wrapped = MiddleDomainDataset(base, parse_mode("16*", 64), teacher_stage=parse_mode("32", 64))
    full = MiddleDomainDataset(base, parse_mode("32", 64))
    sample, reference = wrapped[1], full[1]
    assert set(np.unique(sample["teacher"]["ring"] % 2)) == {1}
    assert set(np.unique(sample["ring"] % 4)) == {1}
    # nested stages: the 16* student's beams are among its 32-beam teacher's
    assert set(np.unique(sample["ring"])) <= set(np.unique(sample["teacher"]["ring"]))
    # the 32-beam teacher scan is the same whichever wrapper builds it, augmentation included
    assert rows(sample["teacher"]["points"]) == rows(reference["points"])


def test_collate_paired_gives_a_teacher_sub_batch(base):
    wrapped = MiddleDomainDataset(base, parse_mode("16*", 64))
    samples = [wrapped[0], wrapped[1]]
    batch = collate_paired(samples)
    teacher = batch["teacher"]
    assert set(teacher) == set(TEACHER_KEYS) and teacher["batch_size"] == 2
    assert teacher["points"].shape[0] == sum(len(s["teacher"]["points"]) for s in samples)
    assert set(teacher["points"][:, 0].unique().tolist()) == {0.0, 1.0}
    assert set(teacher["voxel_coords"][:, 0].unique().tolist()) == {0, 1}
    assert batch["points"].shape[0] == sum(len(s["points"]) for s in samples)
    assert (batch["gt_boxes"] == teacher["gt_boxes"]).all()
    alone = collate_paired([MiddleDomainDataset(base, parse_mode("16*", 64),
                                                with_teacher=False)[0]])
    assert "teacher" not in alone and alone["batch_size"] == 1


def test_ring_or_default_falls_back_to_the_default_labeller_and_ring_is_strict(base,
                                                                                 monkeypatch):
    methods = []

    def spy(self, points, ring=None, seed=0, source=""):
        methods.append((self.method, self.fits_once))
        return np.arange(len(points)) % self.num_beams

    monkeypatch.setattr(SensorLabeller, "labels", spy)
    monkeypatch.setattr(base, "get_ring", lambda frame_id, n: None)
    sample = MiddleDomainDataset(base, parse_mode("16", 64), beam_labels="ring_or_default")[0]
    # the default labeller, fitted once on the split's first frame; kmeans fits every frame
    assert methods == [("default", True)] and "ring" not in sample
    assert MiddleDomainDataset(base, parse_mode("16", 64)).beam_labels.text == "ring_or_default"
    MiddleDomainDataset(base, parse_mode("16", 64), beam_labels="kmeans")[0]
    assert methods == [("default", True), ("kmeans", False)]
    with pytest.raises(InputError, match="frame 000000: BEAM_LABELS='ring' reads the data's ring "
                                         "channel, which this frame has none of: "
                                         "'ring_or_default' labels such frames"):
        MiddleDomainDataset(base, parse_mode("16", 64), beam_labels="ring")[0]
    assert len(methods) == 2  # strict: no labeller was asked


def test_offline_folder_from_beams_downsample(base, layout, tmp_path, capsys):
    folder = tmp_path / "pseudo16"
    assert main(["beams", "downsample", str(layout), "--mode", "16", "--beams", "64",
                 "--method", "kmeans", "--output", str(folder), "--workers", "1",
                 "--quiet"]) == 0
    capsys.readouterr()
    wrapped = MiddleDomainDataset(base, parse_mode("16", 64), offline_dirs={"16": folder})
    sample = wrapped[0]
    assert 0 < len(sample["points"]) and rows(sample["points"]) <= rows(
        sample["teacher"]["points"])
    stored = np.fromfile(folder / "training" / "velodyne" / "000000.bin", np.float32)
    assert len(sample["points"]) <= len(stored) // 4 < len(base.get_lidar("000000"))
    with pytest.raises(InputError, match=r"mode='16' \(stage 16\* needs '16\*'\)"):
        check_offline_folder(folder, parse_mode("16*", 64))
    with pytest.raises(InputError, match="cannot read the beams manifest"):
        check_offline_folder(tmp_path, parse_mode("16", 64))
    manifest = json.loads((folder / "beams_manifest.json").read_text())
    assert manifest["mode"] == "16" and manifest["source_beams"] == 64


def test_bad_pairings_are_input_errors(base):
    with pytest.raises(InputError, match="fewer beams than the student's 32"):
        MiddleDomainDataset(base, parse_mode("32", 64), teacher_stage=parse_mode("16", 64))
    with pytest.raises(InputError, match="is for source_beams=32"):
        MiddleDomainDataset(base, parse_mode("16", 64), teacher_stage=parse_mode("32", 32))
    with pytest.raises(InputError, match=r"^BEAM_LABELS='rings' should be 'ring' \(the data's "):
        MiddleDomainDataset(base, parse_mode("16", 64), beam_labels="rings")
