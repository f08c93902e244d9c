"""KittiDataset on tiny KITTI-layout folders and on the real KITTI frames."""
from __future__ import annotations

import copy
import logging
import re
from pathlib import Path

import numpy as np
import pytest

from data_layout import CALIB, CAR, frame_points, make_layout, write_frame
from st3d_plugin.config import load_config
from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.formats.kitti import fov_mask
from st3d_plugin.errors import InputError
from st3d_plugin.formats.kitti import read_label
from st3d_plugin.ops.box_np import points_in_boxes_np

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "dataset_configs"
CLASSES = ["Car", "Pedestrian", "Cyclist"]


def sim_cfg(features=("x", "y", "z", "intensity"), augment=True):
    cfg = load_config(CONFIGS / "sim_kitti.yaml")
    cfg.POINT_FEATURE_ENCODING.used_feature_list = list(features)
    if augment:
        cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST.insert(0, {
            "NAME": "random_object_rotation", "ROT_UNIFORM_NOISE": [0.5, 0.7], "ROT_PROB": 1.0})
    return cfg


@pytest.fixture(scope="module")
def layout(tmp_path_factory) -> Path:
    return make_layout(tmp_path_factory.mktemp("kitti"))


def source_rows(sample_points: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """Rows of the raw scan the sample's points came from, matched by their unique intensity."""
    order = np.argsort(raw[:, 3])
    rows = order[np.searchsorted(raw[order, 3], sample_points[:, 3])]
    np.testing.assert_array_equal(raw[rows, 3], sample_points[:, 3])
    return rows


def test_sample_keys_boxes_and_fov(layout):
    dataset = KittiDataset(sim_cfg(augment=False), CLASSES, training=False, root_path=layout)
    assert len(dataset) == 4 and dataset.split == "val"
    assert dataset.grid_size.tolist() == [160, 160, 1] and dataset.num_point_features == 4
    sample = dataset[0]
    raw = dataset.get_lidar("000000")
    assert sample["frame_id"] == "000000" and sample["use_lead_xyz"]
    # Van and DontCare are dropped; the Car comes back in the LiDAR frame with class id 1
    assert sample["gt_names"].tolist() == ["Car"]
    np.testing.assert_allclose(sample["gt_boxes"][0, :7], CAR, atol=0.01)
    assert sample["gt_boxes"][0, 7] == 1 and sample["gt_boxes"].dtype == np.float32
    # FOV keeps the car and the points ahead, drops the 200 behind; the ring rides along
    rows = source_rows(sample["points"], raw)
    assert len(rows) == 800 and (rows < 800).all()
    np.testing.assert_array_equal(sample["ring"], rows % 64)
    assert sample["voxel_num_points"].sum() == 800
    assert sample["aug_record"].entries == []


def test_fov_mask_against_the_image_edges():
    points = np.array([[10.0, 0, 0], [-10, 0, 0], [10, 8.8, 0], [10, 8.9, 0], [10, -8.9, 0],
                       [10, 0, -2.6], [10, 0, -2.8]])
    # u = 621 - 700 y / x must be in [0, 1242), v = 187.5 - 700 z / x in [0, 375)
    np.testing.assert_array_equal(fov_mask(points, CALIB, (375, 1242)),
                                  [True, False, True, False, False, True, False])


def test_training_augmentation_keeps_ring_aligned(layout):
    dataset = KittiDataset(sim_cfg(), CLASSES, training=True, root_path=layout)
    sample = dataset[1]
    raw = dataset.get_lidar("000001")
    rows = source_rows(sample["points"], raw)
    np.testing.assert_array_equal(sample["ring"], rows % 64)
    ops = [e["op"] for e in sample["aug_record"].entries]
    assert ops[0] == "object_transform" and "world_rotation" in ops
    assert len(rows) < 800  # the turned car removed some background points in its way
    # the record replays the frame's geometry: the raw in-view scan lands on the sample's points
    replayed, kept = sample["aug_record"].replay_indexed(raw[:800])
    position = np.searchsorted(kept, np.sort(rows))
    np.testing.assert_array_equal(kept[position], np.sort(rows))
    np.testing.assert_allclose(replayed[position][np.argsort(np.argsort(rows))][:, :3],
                               sample["points"][:, :3], atol=1e-5)
    # same index, same epoch: same sample; another epoch: another augmentation
    np.testing.assert_array_equal(dataset[1]["points"], sample["points"])
    dataset.set_epoch(1)
    assert dataset[1]["aug_record"].entries != sample["aug_record"].entries
    # car points stay inside the augmented car box
    inside = points_in_boxes_np(sample["points"], sample["gt_boxes"][:, :7])
    assert inside.sum() > 250


def test_empty_frame_gives_empty_sample(tmp_path, caplog):
    root = make_layout(tmp_path, num_frames=1)
    behind = frame_points(np.random.default_rng(0))[800:]
    write_frame(root, "000000", behind, CAR[None], ["Car"], np.zeros(len(behind), np.uint8))
    dataset = KittiDataset(sim_cfg(("x", "y", "z")), CLASSES, training=True, root_path=root)
    with caplog.at_level(logging.WARNING):
        sample = dataset[0]
    assert "000000" in caplog.text and "no points" in caplog.text
    assert sample["points"].shape == (0, 3) and sample["voxels"].shape == (0, 32, 3)
    assert sample["ring"].shape == (0,) and sample["voxel_coords"].shape == (0, 3)


def test_bad_inputs_name_the_file_or_key(tmp_path):
    root = make_layout(tmp_path, num_frames=2)
    cfg = sim_cfg()
    bad = copy.deepcopy(cfg)
    bad.VOXEL_SIZE = [0.1, 0.1, 4]
    with pytest.raises(InputError, match=r"DATA_CONFIG: unknown keys \['VOXEL_SIZE'\]; known: "
                                         r"\['DATASET', "):
        KittiDataset(bad, CLASSES, True, root_path=root)
    bad = copy.deepcopy(cfg)
    bad.DATA_AUGMENTOR.AUG_CONFIG_LIST.append({"NAME": "gt_sampling"})  # pastes on the raw scan
    with pytest.raises(InputError, match=r"AUG_CONFIG_LIST\[4\]: gt_sampling should come first"):
        KittiDataset(bad, CLASSES, True, root_path=root)
    with pytest.raises(InputError, match=str(root / "ImageSets" / "test.txt")):
        KittiDataset(cfg, CLASSES, True, root_path=root, split="test")
    velodyne = root / "training" / "velodyne" / "000001.bin"
    velodyne.write_bytes(velodyne.read_bytes()[:-6])
    with pytest.raises(InputError, match="000001.bin.*truncated"):
        KittiDataset(cfg, CLASSES, True, root_path=root)[1]
    np.save(root / "training" / "ring" / "000000.npy", np.zeros(5, np.uint8))
    with pytest.raises(InputError, match="000000.npy.*shape"):
        KittiDataset(cfg, CLASSES, True, root_path=root)[0]


SIM_KITTI = CONFIGS / "sim_kitti.yaml"


def _set(cfg, key: str, value) -> None:
    """cfg[a][b][2][c] = value for key 'a.b[2].c'."""
    parts = [int(p) if p.isdigit() else p for p in re.split(r"\.|\[|\]\.?", key) if p]
    node = cfg
    for part in parts[:-1]:
        node = node[part]
    node[parts[-1]] = value


@pytest.mark.parametrize("key, value, wanted", [
    ("DATA_AUGMENTOR.AUG_CONFIG_LIST[0].ROT_PROB", "0.5", r"a number in \[0, 1\]"),
    ("DATA_AUGMENTOR.AUG_CONFIG_LIST[3].WORLD_SCALE_RANGE", [-1.05, 1.05], "numbers > 0"),
    ("DATA_AUGMENTOR.AUG_CONFIG_LIST[3].WORLD_SCALE_RANGE", [1.05, 0.95], "low <= high"),
    ("DATA_AUGMENTOR.AUG_CONFIG_LIST[1].ALONG_AXIS_LIST", "x", r"axes among \['x', 'y'\]"),
    ("DATA_AUGMENTOR.AUG_CONFIG_LIST[1].ALONG_AXIS_LIST", ["x", "z"], r"among \['x', 'y'\]"),
    ("DATA_PROCESSOR[2].VOXEL_SIZE", [0.32, 0.32], "three numbers > 0"),
    ("DATA_PROCESSOR[2].MAX_POINTS_PER_VOXEL", 32.5, "an integer >= 1"),
    ("DATA_PROCESSOR[2].MAX_POINTS_PER_VOXEL", "32", "an integer >= 1"),
    ("POINT_CLOUD_RANGE", [0, -25.6, -3, 51.2, 25.6], "six numbers"),
    ("POINT_CLOUD_RANGE", [0, 25.6, -3, 51.2, -25.6, 1], "each max > its min"),
    ("FOV_POINTS_ONLY", "False", "True or False"),
    ("IMAGE_SHAPE", [375.5, 1242], "two integers >= 1"),
    ("POINT_FEATURE_ENCODING.used_feature_list", "xyz", "a list of distinct column names"),
])
def test_bad_values_fail_at_construction_naming_file_and_key(layout, key, value, wanted):
    """Every value is checked when the dataset is built, in the main process, before a file is
    read (the root does not exist here) or a loader worker starts."""
    cfg = sim_cfg()
    _set(cfg, key, value)
    where = f"{SIM_KITTI}: DATA_CONFIG"
    for training in (True, False):
        with pytest.raises(InputError, match=rf"^{re.escape(f'{where}.{key}={value!r}')} "
                                             rf"should be .*{wanted}"):
            KittiDataset(cfg, CLASSES, training, root_path=layout / "missing", where=where)


def test_unknown_key_in_an_entry_fails_at_construction(layout):
    cfg = sim_cfg()
    cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST[2].ROT_ANGLE = 0.3  # random_world_rotation's key is WORLD_
    with pytest.raises(InputError, match=re.escape(
            f"{SIM_KITTI}: DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST[2]: unknown keys "
            f"['ROT_ANGLE']; known: ['WORLD_ROT_ANGLE']")):
        KittiDataset(cfg, CLASSES, True, root_path=layout, where=f"{SIM_KITTI}: DATA_CONFIG")
    cfg = sim_cfg()
    cfg.DATA_PROCESSOR[0].REMOVE_OUTSIDE = True
    with pytest.raises(InputError, match=re.escape(
            "DATA_CONFIG_TAR.DATA_PROCESSOR[0]: unknown keys ['REMOVE_OUTSIDE']; known: "
            "['REMOVE_OUTSIDE_BOXES']")):
        KittiDataset(cfg, CLASSES, False, root_path=layout, where="DATA_CONFIG_TAR")


def shipped_dataset_configs():
    """(where, dataset config, class names) for every dataset config the repository ships: the
    files under configs/dataset_configs/, and DATA_CONFIG / DATA_CONFIG_TAR of every config
    under configs/ (the target without PSEUDO_BEAMS, as self-training splits it off; the source
    with SN's op too when the config's pretraining is sn)."""
    from st3d_plugin.pretrain.methods import with_size_normalisation
    from st3d_plugin.selftrain.target_dataset import split_target_config

    root = CONFIGS.parent
    out = []
    for path in sorted(root.rglob("*.yaml")):
        cfg = load_config(path)
        name = path.relative_to(root.parent)
        if path.parent == CONFIGS:
            out.append((f"{name}: DATA_CONFIG", cfg, ["Car"]))
            continue
        if "DATA_CONFIG" in cfg:
            out.append((f"{name}: DATA_CONFIG", cfg.DATA_CONFIG, cfg.CLASS_NAMES))
            if cfg.get("PRETRAIN_METHOD") == "sn":
                out.append((f"{name}: DATA_CONFIG (sn)",
                            with_size_normalisation(cfg).DATA_CONFIG, cfg.CLASS_NAMES))
        if "DATA_CONFIG_TAR" in cfg:
            out.append((f"{name}: DATA_CONFIG_TAR", split_target_config(cfg.DATA_CONFIG_TAR)[0],
                        cfg.CLASS_NAMES))
    return out


def test_every_shipped_dataset_config_validates(layout):
    configs = shipped_dataset_configs()
    assert len(configs) >= 30 and any("DATA_CONFIG_TAR" in w for w, _, _ in configs)
    used, listed = set(), set()
    for where, cfg, names in configs:
        for training in (True, False):
            dataset = KittiDataset(cfg, names, training, root_path=layout, where=where)
            used.update(op["NAME"] for op in dataset.augmentor.ops)
        listed.update(op["NAME"] for op in cfg.get("DATA_AUGMENTOR", {}).get("AUG_CONFIG_LIST", []))
    world = {"random_world_flip", "random_world_rotation", "random_world_scaling"}
    objects = {"random_object_scaling", "random_object_rotation"}
    assert used == world | {"normalize_object_size"}
    # the self-training targets list ST3D's object-level ops but disable them
    # (DISABLE_AUG_LIST, as ST3D's Waymo -> nuScenes config does; docs/self_training.md)
    assert objects <= listed - used


def test_predictions_to_annotations_round_trip(tmp_path, layout):
    dataset = KittiDataset(sim_cfg(), CLASSES, training=False, root_path=layout)
    label = read_label(layout / "training" / "label_2" / "000002.txt")
    pred = {"pred_boxes": CAR[None], "pred_scores": np.array([0.9]), "pred_labels": np.array([1])}
    annos = dataset.predictions_to_annotations(pred, "000002")
    assert annos["name"].tolist() == ["Car"] and annos["frame_id"] == "000002"
    np.testing.assert_allclose(annos["location"], label["location"][:1], atol=0.01)
    np.testing.assert_allclose(annos["dimensions"], label["dimensions"][:1], atol=0.01)
    np.testing.assert_allclose(annos["rotation_y"], label["rotation_y"][:1], atol=0.01)
    np.testing.assert_allclose(annos["bbox"], label["bbox"][:1], atol=0.01)
    np.testing.assert_allclose(annos["alpha"], -np.arctan2(-CAR[1], CAR[0]) - CAR[6] - np.pi / 2)
    assert (annos["bbox"][:, :2] >= 0).all() and (annos["bbox"][:, 2] <= 1241).all()
    empty = dataset.predictions_to_annotations(
        {"pred_boxes": np.zeros((0, 7)), "pred_scores": np.zeros(0),
         "pred_labels": np.zeros(0, int)}, "000003")
    assert len(empty["name"]) == 0 and len(empty["score"]) == 0
    with pytest.raises(InputError, match="pred_labels"):
        dataset.predictions_to_annotations(dict(pred, pred_labels=np.array([4])), "000002")
    # written as KITTI detection files, one per frame, read back with their score
    paths = dataset.write_predictions([annos, empty], tmp_path / "det")
    assert [p.name for p in paths] == ["000002.txt", "000003.txt"]
    back = read_label(paths[0])
    np.testing.assert_allclose(back["score"], [0.9])
    np.testing.assert_allclose(back["location"], annos["location"], atol=0.01)
    assert paths[1].read_text() == ""


def test_detections_hold_kitti_angles_whatever_the_heading(tmp_path, layout):
    """A detector's heading may lie anywhere (a residual added to an anchor, a direction bin's
    half turn): rotation_y and alpha are written in [-pi, pi), as KITTI's files hold them."""
    dataset = KittiDataset(sim_cfg(), CLASSES, training=False, root_path=layout)
    turns = CAR[None].repeat(4, axis=0)
    turns[:, 6] = CAR[6] + np.array([0.0, 2 * np.pi, -4 * np.pi, 7.81 - CAR[6]])
    annos = dataset.predictions_to_annotations(
        {"pred_boxes": turns, "pred_scores": np.full(4, 0.9), "pred_labels": np.ones(4, int)},
        "000002")
    for key in ("rotation_y", "alpha"):
        assert ((annos[key] >= -np.pi) & (annos[key] < np.pi)).all(), key
    np.testing.assert_allclose(annos["rotation_y"][:3], annos["rotation_y"][0], atol=1e-9)
    back = read_label(dataset.write_predictions([annos], tmp_path / "det")[0])
    assert (np.abs(back["rotation_y"]) <= np.pi + 0.005).all()
    assert (np.abs(back["alpha"]) <= np.pi + 0.005).all()


def test_evaluation_of_perfect_predictions(layout):
    dataset = KittiDataset(sim_cfg(), CLASSES, training=False, root_path=layout)
    det = [dataset.predictions_to_annotations(
        {"pred_boxes": CAR[None], "pred_scores": np.array([0.8]), "pred_labels": np.array([1])},
        frame_id) for frame_id in dataset.frame_ids]
    results = dataset.evaluation(det, ["Car"])["Car"]
    # 4 ground truths fill only the first 4 of the official 41 recall samples: 3 of R40's 40
    assert results["3d"]["R40"]["moderate"] == pytest.approx(100 * 3 / 40)
    assert results["bev"] == results["3d"] and results["bbox"] == results["3d"]
    shifted = [dict(d, location=d["location"] + [0, 0, 3.0]) for d in det]
    assert dataset.evaluation(shifted, ["Car"])["Car"]["3d"]["R40"]["moderate"] == 0.0


def test_shift_coor_moves_points_and_boxes_and_predictions_come_back(layout):
    """ST3D's SHIFT_COOR: points and boxes in the frame the model sees, predictions back in
    the sensor's frame (KITTI files), pseudo labels taken in the model's frame; the middle
    domain thins in the sensor's frame and shifts after."""
    from st3d_plugin.beams.plan import parse_mode
    from st3d_plugin.data.paired import MiddleDomainDataset

    shift = np.array([1.0, -2.0, 0.5])
    plain = KittiDataset(sim_cfg(augment=False), CLASSES, training=False, root_path=layout)
    cfg = sim_cfg(augment=False)
    cfg.SHIFT_COOR = shift.tolist()
    moved = KittiDataset(cfg, CLASSES, training=False, root_path=layout)
    before, after = plain[0], moved[0]
    # the z shift keeps every point inside the range: the same points, moved
    np.testing.assert_allclose(after["points"][:, :3], before["points"][:, :3] + shift,
                               atol=1e-5)
    np.testing.assert_allclose(after["gt_boxes"][:, :3], before["gt_boxes"][:, :3] + shift,
                               atol=1e-5)
    np.testing.assert_array_equal(after["gt_boxes"][:, 3:], before["gt_boxes"][:, 3:])
    # a perfect prediction in the model's frame is the label in the KITTI file
    pred = {"pred_boxes": after["gt_boxes"][:, :7], "pred_scores": np.array([0.9]),
            "pred_labels": np.array([1])}
    annos = moved.predictions_to_annotations(pred, "000000")
    label = read_label(layout / "training" / "label_2" / "000000.txt")
    car = label["name"] == "Car"
    np.testing.assert_allclose(annos["location"], label["location"][car], atol=0.01)
    np.testing.assert_allclose(annos["boxes_lidar"], before["gt_boxes"][:, :7], atol=1e-5)
    unmoved = plain.predictions_to_annotations(dict(pred, pred_boxes=before["gt_boxes"][:, :7]),
                                               "000000")
    assert moved.evaluation([annos], ["Car"]) == plain.evaluation([unmoved], ["Car"])
    # pseudo labels come in the model's frame and are not shifted twice
    moved.set_label_source(lambda frame_id: (pred["pred_boxes"], np.array([1.0])))
    np.testing.assert_allclose(moved[0]["gt_boxes"][:, :7], pred["pred_boxes"], atol=1e-5)
    moved.set_label_source(None)
    # the pseudo low-beam view: thinned as without the shift, then shifted the same way
    stage = parse_mode("32", 64)
    views = [MiddleDomainDataset(dataset, stage, with_teacher=False)[0]
             for dataset in (plain, moved)]
    np.testing.assert_allclose(views[1]["points"][:, :3], views[0]["points"][:, :3] + shift,
                               atol=1e-5)
    assert 0 < len(views[0]["points"]) < len(before["points"])
    with pytest.raises(InputError, match="SHIFT_COOR"):
        KittiDataset(dict(cfg, SHIFT_COOR=[0.0, 1.8]), CLASSES, training=False,
                     root_path=layout)


@pytest.fixture(scope="module")
def real_root(realdata, tmp_path_factory) -> Path:
    """The real frames through a split file, linked (never copied)."""
    root = tmp_path_factory.mktemp("realkitti")
    (root / "training").symlink_to(realdata / "kitti" / "training")
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "val.txt").write_text("000000\n000001\n000002\n")
    return root


def test_real_frames_boxes_hold_their_points(real_root):
    cfg = load_config(CONFIGS / "kitti_dataset.yaml")
    dataset = KittiDataset(cfg, ["Car", "Pedestrian", "Cyclist"], training=False,
                           root_path=real_root)
    counts = {}
    for i in range(3):
        sample = dataset[i]
        boxes = sample["gt_boxes"][:, :7]
        inside = points_in_boxes_np(sample["points"], boxes).sum(1)
        turned = boxes.copy()
        turned[:, 6] += np.pi / 2
        beside = boxes.copy()
        beside[:, 1] += 3.0
        for name, n, n_turned, n_beside in zip(sample["gt_names"], inside,
                                               points_in_boxes_np(sample["points"], turned).sum(1),
                                               points_in_boxes_np(sample["points"], beside).sum(1)):
            counts.setdefault(name, []).append(int(n))
            if name == "Car":
                assert n > n_turned
                if n > 50:  # the near car (000002) stands alone: 3 m to its side is empty
                    assert n_beside == 0
    assert sorted(counts) == ["Car", "Cyclist", "Pedestrian"]
    assert min(counts["Car"]) >= 9 and max(counts["Car"]) >= 60
    assert counts["Pedestrian"][0] > 300
    assert all(n >= 1 for n in sum(counts.values(), []))
