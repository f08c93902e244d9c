"""Ground-truth sampling: the database ``st3d-ld database`` builds (json + npy, checked, reused),
the gt_sampling op with OpenPCDet's keys, and pasted objects that stay on their own lasers in the
middle domain's pseudo low-beam scans."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from data_layout import frame_points, write_frame
from st3d_plugin.beams.downsample import frame_seed, kept_beam_offset, select_points
from st3d_plugin.beams.plan import parse_mode
from st3d_plugin.beams.sensor_labeller import SensorLabeller
from st3d_plugin.cli.main import main
from st3d_plugin.config import load_config
from st3d_plugin.data.augmentation import AugmentationRecord, bev_overlap
from st3d_plugin.data.gt_database import build_database, database_files, load_database
from st3d_plugin.data.gt_sampling import parse_config
from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.data.paired import MiddleDomainDataset
from st3d_plugin.errors import InputError
from st3d_plugin.formats.kitti import difficulty_levels, fov_mask, read_calib, read_label

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "dataset_configs"
CLASSES = ["Car", "Pedestrian", "Cyclist"]
INFO = "gt_database/dbinfos_train.json"


def gt_op(**changes):
    """A gt_sampling entry as in OpenPCDet's KITTI configs; a change to None drops the key."""
    op = {"NAME": "gt_sampling", "DB_INFO_PATH": [INFO],
          "PREPARE": {"filter_by_min_points": ["Car:5"], "filter_by_difficulty": [-1]},
          "SAMPLE_GROUPS": ["Car:15"], "NUM_POINT_FEATURES": 4, "DATABASE_WITH_FAKELIDAR": False,
          "REMOVE_EXTRA_WIDTH": [0.0, 0.0, 0.0], "LIMIT_WHOLE_SCENE": True,
          "USE_ROAD_PLANE": False}
    op.update(changes)
    return {k: v for k, v in op.items() if v is not None}


def data_cfg(*ops, disable=()):
    cfg = load_config(CONFIGS / "sim_kitti.yaml")
    cfg.POINT_FEATURE_ENCODING.used_feature_list = ["x", "y", "z", "intensity"]
    cfg.DATA_AUGMENTOR = {"DISABLE_AUG_LIST": list(disable), "AUG_CONFIG_LIST": list(ops)}
    return cfg


def dataset(root, *ops, classes=CLASSES, training=True, split=None, disable=()):
    return KittiDataset(data_cfg(*ops, disable=disable), classes, training=training,
                        root_path=root, split=split)


def rows(points: np.ndarray) -> set:
    return {row.tobytes() for row in np.ascontiguousarray(points, dtype=np.float32)}


def inside_box(points: np.ndarray, box) -> np.ndarray:
    """Points in one box, computed here in the box frame (strict in x-y, inclusive in z)."""
    box = np.asarray(box, dtype=np.float64)
    offset = points[:, :3].astype(np.float64) - box[:3]
    cos, sin = np.cos(-box[6]), np.sin(-box[6])
    local = np.column_stack([offset[:, 0] * cos - offset[:, 1] * sin,
                             offset[:, 0] * sin + offset[:, 1] * cos, offset[:, 2]])
    return ((np.abs(local[:, 0]) < box[3] / 2) & (np.abs(local[:, 1]) < box[4] / 2)
            & (np.abs(local[:, 2]) <= box[5] / 2))


def pasted_slices(frame):
    """(entry object, slice of its rows in the composed raw scan) per pasted object."""
    start, out = 0, []
    for obj in frame.paste_entry["objects"]:
        out.append((obj, slice(start, start + obj["num_points"])))
        start += obj["num_points"]
    return out


@pytest.fixture(scope="module")
def sim_root(tiny_sim_data, tmp_path_factory) -> Path:
    """A copy of the tiny simulated root (64 beams, ring sidecars) with its train database."""
    root = tmp_path_factory.mktemp("gt") / "source"
    shutil.copytree(tiny_sim_data / "kitti_like" / "tiny" / "source", root)
    assert build_database(root).written
    return root


def fresh_copy(sim_root: Path, tmp_path: Path) -> Path:
    root = tmp_path / "root"
    shutil.copytree(sim_root, root)
    return root


# ---- the database ---------------------------------------------------------------------------

def test_database_round_trip_holds_each_objects_full_scan_points(sim_root):
    files = database_files(sim_root, "train")
    document = json.loads(files.info.read_text())
    points = np.load(files.points, allow_pickle=False)
    ring = np.load(files.ring, allow_pickle=False)
    assert points.dtype == np.float32 and points.shape[1] == 4 and ring.dtype == np.uint8
    assert document["manifest"]["frame_ids"] == ["000000", "000001", "000002", "000003"]
    entries = [e for name in sorted(document["infos"]) for e in document["infos"][name]]
    assert {e["name"] for e in entries} == {"Car", "Pedestrian", "Cyclist"}
    covered = np.zeros(len(points), dtype=int)
    outside_camera = 0
    for entry in entries:
        raw = np.fromfile(sim_root / "training" / "velodyne" / f"{entry['frame_id']}.bin",
                          np.float32).reshape(-1, 4)
        raw_ring = np.load(sim_root / "training" / "ring" / f"{entry['frame_id']}.npy")
        box = np.array(entry["box3d_lidar"])
        mine = slice(entry["point_offset"], entry["point_offset"] + entry["num_points_in_gt"])
        covered[mine] += 1
        inside = inside_box(raw, box)
        assert entry["num_points_in_gt"] == inside.sum()
        expected = raw[inside].copy()
        expected[:, :3] = (raw[inside, :3].astype(np.float64) - box[:3]).astype(np.float32)
        np.testing.assert_array_equal(points[mine], expected)  # relative to the box centre
        np.testing.assert_array_equal(ring[mine], raw_ring[inside])
        label = read_label(sim_root / "training" / "label_2" / f"{entry['frame_id']}.txt")
        assert label["name"][entry["gt_idx"]] == entry["name"]
        assert entry["difficulty"] == difficulty_levels(label)[entry["gt_idx"]]
        calib = read_calib(sim_root / "training" / "calib" / f"{entry['frame_id']}.txt")
        outside_camera += (~fov_mask(raw[inside], calib, (375, 1242))).sum()
    assert (covered == 1).all()  # the objects tile the points file
    assert outside_camera > 0  # taken from the full raw scan, not from its camera crop
    assert {e["difficulty"] for e in entries} == {-1, 0, 1, 2}
    database = load_database(files.info)
    assert database.counts() == {k: len(v) for k, v in sorted(document["infos"].items())}
    np.testing.assert_array_equal(database.ring, ring)


def test_difficulty_follows_kittis_height_occlusion_and_truncation_limits():
    top = 100.0
    annos = {"bbox": np.array([[0, top, 10, top + h] for h in (41, 40, 26, 25, 41, 41, 41, 41)]),
             "occluded": np.array([0, 0, 0, 0, 1, 2, 3, 0]),
             "truncated": np.array([0.15, 0, 0, 0, 0, 0, 0, 0.51])}
    assert difficulty_levels(annos).tolist() == [0, 1, 1, -1, 1, 2, -1, -1]


def test_rerun_with_an_up_to_date_database_writes_nothing(sim_root, capsys):
    folder = sim_root / "gt_database"
    before = {p.name: (p.stat().st_mtime_ns, p.stat().st_ino) for p in folder.iterdir()}
    assert main(["database", str(sim_root), "--quiet"]) == 0
    assert "up to date, nothing written" in capsys.readouterr().out
    assert not build_database(sim_root, workers=2).written
    after = {p.name: (p.stat().st_mtime_ns, p.stat().st_ino) for p in folder.iterdir()}
    assert after == before


def test_workers_build_the_same_database_and_classes_select(sim_root, tmp_path):
    root = fresh_copy(sim_root, tmp_path)
    shutil.rmtree(root / "gt_database")
    assert build_database(root, workers=2).written
    alone = load_database(database_files(sim_root, "train").info)
    parallel = load_database(database_files(root, "train").info)
    np.testing.assert_array_equal(parallel.points, alone.points)
    assert parallel.infos == alone.infos
    result = build_database(root, classes=["Car"])  # another class list: rebuilt
    cars = load_database(database_files(root, "train").info)
    assert result.written and result.counts == {"Car": len(alone.infos["Car"])}
    assert cars.manifest["classes"] == ["Car"] and list(cars.infos) == ["Car"]
    with pytest.raises(InputError, match="built for classes \\[\\['Car'\\]\\]"):
        dataset(root, gt_op(SAMPLE_GROUPS=["Car:15", "Pedestrian:5"]))


def test_a_changed_label_file_or_split_is_detected_then_rebuilt(sim_root, tmp_path):
    root = fresh_copy(sim_root, tmp_path)
    dataset(root, gt_op())  # current: accepted
    label = root / "training" / "label_2" / "000001.txt"
    label.write_text(label.read_text().replace("Car", "Van", 1))
    stale = r"dbinfos_train.json: the label files of split 'train' changed.*rebuild with st3d-ld "
    with pytest.raises(InputError, match=stale + r"database .* --split train"):
        dataset(root, gt_op())
    assert build_database(root).written
    dataset(root, gt_op())
    split = root / "ImageSets" / "train.txt"
    split.write_text("000000\n000001\n000002\n")
    with pytest.raises(InputError, match=r"built for another list of frames.*train.txt"):
        dataset(root, gt_op())
    assert build_database(root).written
    assert load_database(database_files(root, "train").info).manifest["frame_ids"] == [
        "000000", "000001", "000002"]


@pytest.mark.parametrize("damage, named", [
    ("truncate_points", "points_train.npy"), ("flip_points", "points_train.npy"),
    ("truncate_info", "dbinfos_train.json"), ("remove_ring", "ring_train.npy"),
    ("remove_points", "points_train.npy")])
def test_a_truncated_corrupt_or_missing_file_is_named(sim_root, tmp_path, damage, named):
    root = fresh_copy(sim_root, tmp_path)
    files = database_files(root, "train")
    if damage == "truncate_points":
        files.points.write_bytes(files.points.read_bytes()[:-100])
    elif damage == "flip_points":
        data = bytearray(files.points.read_bytes())
        data[-5] ^= 0xFF
        files.points.write_bytes(bytes(data))
    elif damage == "truncate_info":
        files.info.write_text(files.info.read_text()[:500])
    elif damage == "remove_ring":
        files.ring.unlink()
    else:
        files.points.unlink()
    with pytest.raises(InputError, match=rf"{named}: .*st3d-ld database"):
        load_database(files.info)
    with pytest.raises(InputError, match=named):
        dataset(root, gt_op())
    assert build_database(root).written  # the command repairs it
    load_database(files.info)


def test_a_missing_database_names_the_path_and_the_command(tmp_path, sim_root):
    root = fresh_copy(sim_root, tmp_path)
    shutil.rmtree(root / "gt_database")
    with pytest.raises(InputError, match=r"DB_INFO_PATH .*dbinfos_train.json does not exist; "
                                         r"build it with st3d-ld database"):
        dataset(root, gt_op())
    # a test-mode dataset and a disabled op do not read the database
    dataset(root, gt_op(), training=False)
    dataset(root, gt_op(), disable=["gt_sampling"])
    assert main(["database", str(tmp_path / "nowhere"), "--quiet"]) == 2


# ---- the op's configuration -----------------------------------------------------------------

@pytest.mark.parametrize("changes, message", [
    ({"DB_PATH": ["x"]}, r": unknown keys \['DB_PATH'\]; known: \['DATABASE_WITH_FAKELIDAR'"),
    ({"SAMPLE_GROUPS": None}, r"\.SAMPLE_GROUPS is missing"),
    ({"PREPARE": None}, r"\.PREPARE is missing"),
    ({"NUM_POINT_FEATURES": "4"}, r"\.NUM_POINT_FEATURES='4' should be an integer >= 3"),
    ({"NUM_POINT_FEATURES": 2}, r"\.NUM_POINT_FEATURES=2 should be an integer >= 3"),
    ({"SAMPLE_GROUPS": ["Car15"]}, r"\.SAMPLE_GROUPS=\['Car15'\] should be a list of 'Class:N'"),
    ({"SAMPLE_GROUPS": "Car:15"}, r"\.SAMPLE_GROUPS='Car:15' should be a list"),
    ({"DB_INFO_PATH": INFO}, r"\.DB_INFO_PATH=.* should be a non-empty list"),
    ({"DB_INFO_PATH": []}, r"\.DB_INFO_PATH=\[\] should be a non-empty list"),
    ({"REMOVE_EXTRA_WIDTH": [0.0, 0.0]}, r"\.REMOVE_EXTRA_WIDTH=.* should be three numbers >= 0"),
    ({"REMOVE_EXTRA_WIDTH": [0.0, -0.1, 0.0]}, r"\.REMOVE_EXTRA_WIDTH=.* three numbers >= 0"),
    ({"LIMIT_WHOLE_SCENE": "yes"}, r"\.LIMIT_WHOLE_SCENE='yes' should be True or False"),
    ({"PREPARE": {"filter_by_size": []}}, r"\.PREPARE: unknown keys \['filter_by_size'\]"),
    ({"PREPARE": {"filter_by_min_points": ["Car"]}},
     r"\.PREPARE\.filter_by_min_points=\['Car'\] should be a list of 'Class:N'"),
    ({"PREPARE": {"filter_by_difficulty": ["hard"]}},
     r"\.PREPARE\.filter_by_difficulty=.* a list of difficulties to drop among \[-1, 0, 1, 2\]"),
    ({"USE_ROAD_PLANE": True}, r"\.USE_ROAD_PLANE=True should be False: .*no road planes"),
    ({"DATABASE_WITH_FAKELIDAR": True}, r"\.DATABASE_WITH_FAKELIDAR=True should be False"),
])
def test_bad_keys_are_input_errors_naming_the_key(sim_root, changes, message):
    with pytest.raises(InputError, match=rf"^DATA_AUGMENTOR\.AUG_CONFIG_LIST\[0\]{message}"):
        parse_config(gt_op(**changes), "DATA_AUGMENTOR.AUG_CONFIG_LIST[0]")
    with pytest.raises(InputError,  # checked in test mode too, the dataset naming its config
                       match=rf"^DATA_CONFIG\.DATA_AUGMENTOR\.AUG_CONFIG_LIST\[0\]{message}"):
        dataset(sim_root, gt_op(**changes), training=False)


def test_prepare_filters_parse():
    config = parse_config(gt_op(PREPARE={"filter_by_difficulty": [-1, 2]}), "gt")
    assert config.min_points == () and config.drop_difficulties == (-1, 2)
    assert parse_config(gt_op(), "gt").min_points == (("Car", 5),)


def test_gt_sampling_must_come_first_and_match_the_database(sim_root):
    flip = {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]}
    with pytest.raises(InputError, match=r"AUG_CONFIG_LIST\[1\]: gt_sampling should come first"):
        dataset(sim_root, flip, gt_op())
    with pytest.raises(InputError, match="NUM_POINT_FEATURES=5, but .* 4 columns"):
        dataset(sim_root, gt_op(NUM_POINT_FEATURES=5))
    with pytest.raises(InputError, match="unknown augmentation NAME='gt_sample'.*'gt_sampling'"):
        dataset(sim_root, gt_op(NAME="gt_sample"))


# ---- sampling -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def spread_root(tmp_path_factory) -> Path:
    """Train frames 000000..000005 each with one Car at its own place and a Van; val frame
    000006 with a Car clear of all of them: no drawn object can collide."""
    root = tmp_path_factory.mktemp("spread")
    rng = np.random.default_rng(0)
    van = [40.0, -12.0, -0.8, 5.0, 2.0, 2.2, 0.0]
    for i in range(7):
        car = np.array([10.0 + 6 * i, 5.0, -1.0, 4.0, 1.8, 1.5, 0.1]) if i < 6 else \
            np.array([12.0, -5.0, -1.0, 4.0, 1.8, 1.5, 0.0])
        points = frame_points(rng, car)
        write_frame(root, f"{i:06d}", points, np.vstack([car, van]), ["Car", "Van"],
                    (np.arange(len(points)) % 64).astype(np.uint8))
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("".join(f"{i:06d}\n" for i in range(6)))
    (root / "ImageSets" / "val.txt").write_text("000006\n")
    build_database(root)
    return root


@pytest.mark.parametrize("limit, cars", [(True, 4), (False, 5)])
def test_sampling_reaches_the_sample_groups(spread_root, limit, cars):
    data = dataset(spread_root, gt_op(SAMPLE_GROUPS=["Car:4", "Van:2"], LIMIT_WHOLE_SCENE=limit,
                                      PREPARE={}), classes=["Car"], split="val")
    for epoch in range(3):
        data.set_epoch(epoch)
        frame = data.raw_frame(0, data.sample_rng(0))
        assert (frame.class_ids == 1).sum() == cars  # the frame's own Car counts with the limit
        assert {o["name"] for o in frame.paste_entry["objects"]} == {"Car"}  # Van: not trained
        assert len({o["frame_id"] for o in frame.paste_entry["objects"]}) == cars - 1
        sample = data.sample_from_frame(frame, data.sample_rng(0))
        assert (sample["gt_names"] == "Car").sum() == cars


def test_pasted_boxes_never_overlap_and_scene_points_inside_them_go(sim_root):
    data = dataset(sim_root, gt_op(REMOVE_EXTRA_WIDTH=[0.5, 0.5, 0.3], PREPARE={},
                                   SAMPLE_GROUPS=["Car:25", "Pedestrian:6"]))
    sampler = data.gt_sampler
    drawn = pasted = removed = 0
    for epoch in range(4):
        data.set_epoch(epoch)
        for index, frame_id in enumerate(data.frame_ids):
            raw = data.get_lidar(frame_id)
            ring = data.get_ring(frame_id, len(raw))
            boxes, class_ids = data._objects(frame_id, data.get_calib(frame_id))
            paste = sampler(frame_id, raw, ring, boxes, class_ids, data.sample_rng(index))
            if paste is None:
                continue
            new = paste.boxes[len(boxes):]
            drawn, pasted = drawn + paste.num_drawn, pasted + len(new)
            assert not bev_overlap(new, boxes).any()
            mutual = bev_overlap(new, new)
            assert not mutual[~np.eye(len(new), dtype=bool)].any()
            count = sum(o["num_points"] for o in paste.entry["objects"])
            scene = paste.points[count:]
            enlarged = new.copy()
            enlarged[:, 3:6] += [0.5, 0.5, 0.3]
            gone = np.zeros(len(raw), dtype=bool)
            for box in enlarged:
                assert not inside_box(scene, box).any()
                gone |= inside_box(raw, box)
            assert rows(scene) == rows(raw[~gone]) and len(scene) == (~gone).sum()
            np.testing.assert_array_equal(paste.ring[count:], ring[~gone])
            removed += gone.sum()
    assert pasted > 0 and drawn > pasted and removed > 0  # collisions and removals happened


def test_a_paste_is_reproducible_per_seed_epoch_index_and_differs_across_epochs(sim_root):
    data = dataset(sim_root, gt_op(PREPARE={}))
    first = [data.raw_frame(i, data.sample_rng(i)) for i in range(len(data))]
    again = [data.raw_frame(i, data.sample_rng(i)) for i in range(len(data))]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.points, b.points)
        assert a.paste_entry == b.paste_entry
    np.testing.assert_array_equal(data[1]["points"], data[1]["points"])
    data.set_epoch(1)
    later = [data.raw_frame(i, data.sample_rng(i)) for i in range(len(data))]
    assert any(a.paste_entry != b.paste_entry for a, b in zip(first, later))
    assert sum(a.paste_entry is not None for a in first) > 0


def test_prepare_filters_the_database_per_class(sim_root):
    every = dataset(sim_root, gt_op(PREPARE={})).gt_sampler.pools
    database = load_database(database_files(sim_root, "train").info)
    filtered = dataset(sim_root, gt_op(PREPARE={
        "filter_by_min_points": ["Car:100", "Pedestrian:0"],
        "filter_by_difficulty": [-1, 0]})).gt_sampler.pools
    cars = [e for e in database.infos["Car"]
            if e["num_points_in_gt"] >= 100 and e["difficulty"] not in (-1, 0)]
    assert len(every["Car"]) == len(database.infos["Car"]) > len(filtered["Car"]) == len(cars) > 0
    assert (filtered["Car"].counts >= 100).all()
    assert not np.isin(filtered["Car"].difficulty, [-1, 0]).any()
    walkers = [e for e in database.infos["Pedestrian"] if e["difficulty"] not in (-1, 0)]
    assert len(filtered["Pedestrian"]) == len(walkers)  # 'Pedestrian:0': no minimum
    data = dataset(sim_root, gt_op(PREPARE={"filter_by_min_points": ["Car:100"]}))
    for epoch in range(3):
        data.set_epoch(epoch)
        for i in range(len(data)):
            frame = data.raw_frame(i, data.sample_rng(i))
            if frame.paste_entry is not None:
                assert min(o["num_points"] for o in frame.paste_entry["objects"]) >= 100


def test_pasted_objects_are_boxes_of_their_class_that_later_ops_move(sim_root):
    rotate = {"NAME": "random_object_rotation", "ROT_UNIFORM_NOISE": [-0.2, 0.2], "ROT_PROB": 1.0}
    data = dataset(sim_root, gt_op(PREPARE={}), rotate)
    moved = 0
    for i in range(len(data)):
        sample = data[i]
        entries = sample["aug_record"].to_list()
        if entries[0]["op"] != "gt_sampling":
            continue
        pasted = np.array([o["box3d_lidar"] for o in entries[0]["objects"]])
        for entry in entries[1:]:
            old = np.array(entry["old_boxes"]).reshape(-1, 7)
            moved += sum(np.isclose(old, box).all(axis=1).any() for box in pasted)
        again = AugmentationRecord.from_list(json.loads(json.dumps(entries)))
        assert again.to_list() == entries
    assert moved > 0


def test_without_gt_sampling_or_with_it_disabled_the_samples_are_unchanged(sim_root):
    flip = {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"]}
    plain, disabled = dataset(sim_root, flip), dataset(sim_root, gt_op(), flip,
                                                       disable=["gt_sampling"])
    assert disabled.gt_sampler is None
    for i in range(len(plain)):
        a, b = plain[i], disabled[i]
        for key in ("points", "ring", "voxels", "gt_boxes"):
            np.testing.assert_array_equal(a[key], b[key])


# ---- the middle domain ----------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["16*", "16"])
def test_pasted_objects_keep_exactly_their_points_on_the_kept_lasers(sim_root, mode):
    """The key property: the student's scan is the thinning of the composed raw scan, so a
    pasted object's points in it are the object's points (as the teacher sees them) that lie on
    the kept lasers; all of them for 16, the per-beam point pick of the composed scan for 16*."""
    stage = parse_mode(mode, 64)
    base = dataset(sim_root, gt_op(PREPARE={}, SAMPLE_GROUPS=["Car:20"]))
    wrapped = MiddleDomainDataset(base, stage)
    kept_lasers = np.arange(kept_beam_offset(stage.beam_stride), 64, stage.beam_stride)
    checked = dropped = 0
    for index in range(len(base)):
        frame = base.raw_frame(index, base.sample_rng(index))
        sample = wrapped[index]
        student, teacher = sample["points"], sample["teacher"]
        # the student is the thinning of the composed raw scan (FOV crop and range mask after)
        keep = select_points(frame.points, frame.ring.astype(np.int64), stage,
                             seed=frame_seed(frame.frame_id))
        thinned = frame.points[keep & fov_mask(frame.points, frame.calib, base.image_shape)]
        assert rows(student) == rows(thinned) & rows(teacher["points"])
        assert np.isin(sample["ring"], kept_lasers).all()
        if frame.paste_entry is None:
            continue
        for pasted, where in pasted_slices(frame):
            # the object as its own frame's scan holds it, on its own lasers
            source = base.get_lidar(pasted["frame_id"])
            inside = inside_box(source, pasted["box3d_lidar"])
            np.testing.assert_allclose(frame.points[where], source[inside], atol=1e-5)
            np.testing.assert_array_equal(
                frame.ring[where], base.get_ring(pasted["frame_id"], len(source))[inside])
            obj = rows(frame.points[where])
            in_teacher = np.array([row.tobytes() in obj for row in teacher["points"]], bool)
            on_kept = in_teacher & np.isin(teacher["ring"], kept_lasers)
            expected = rows(teacher["points"][on_kept])
            got = rows(student) & obj
            assert got <= expected
            if stage.point_stride == 1:
                assert got == expected
            checked += len(expected)
            dropped += (in_teacher & ~on_kept).sum()
    assert checked > 0 and dropped > 0  # pasted points on kept and on dropped lasers were seen


def test_the_labeller_labels_the_composed_scan_without_ring_labels(sim_root, monkeypatch):
    base = dataset(sim_root, gt_op(PREPARE={}))
    frames = [base.raw_frame(i, base.sample_rng(i)) for i in range(len(base))]
    index = next(i for i, f in enumerate(frames) if f.paste_entry is not None)
    seen = []

    def spy(self, points, ring=None, seed=0, source=""):
        seen.append(points.copy())
        return np.arange(len(points)) % self.num_beams

    monkeypatch.setattr(SensorLabeller, "labels", spy)
    wrapped = MiddleDomainDataset(base, parse_mode("16", 64), beam_labels="default")
    wrapped[index]
    np.testing.assert_array_equal(seen[-1], frames[index].points)
    assert len(seen[-1]) != len(base.get_lidar(frames[index].frame_id))


def test_offline_pseudo_scans_are_refused_with_gt_sampling(sim_root, tmp_path):
    folder = tmp_path / "pseudo16"
    assert main(["beams", "downsample", str(sim_root), "--mode", "16", "--beams", "64",
                 "--output", str(folder), "--workers", "1", "--quiet"]) == 0
    base = dataset(sim_root, gt_op())
    with pytest.raises(InputError, match=r"offline pseudo scans \['16'\].*disable gt_sampling"):
        MiddleDomainDataset(base, parse_mode("16", 64), offline_dirs={"16": folder})
    MiddleDomainDataset(dataset(sim_root), parse_mode("16", 64), offline_dirs={"16": folder})
