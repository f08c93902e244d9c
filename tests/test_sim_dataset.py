"""`st3d-ld simulate`: KITTI files a reader parses, determinism, resume, workers, labels that
agree with the points, ring sidecars, beam statistics through `beams stats`, bad arguments."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from st3d_plugin.beams.labelling import label_beams
from st3d_plugin.beams.pointio import read_points
from st3d_plugin.beams.profiles import load_profile
from st3d_plugin.beams.rings import kitti_raw_order_rings
from st3d_plugin.cli.main import main
from st3d_plugin.formats.kitti import boxes_camera_to_lidar, read_calib, read_label
from st3d_plugin.formats.kitti import fov_mask
from st3d_plugin.sim.camera import Camera
from st3d_plugin.sim import dataset
from st3d_plugin.sim.dataset import frame_scene, render
from st3d_plugin.sim.kitti_writer import read_ring
from st3d_plugin.sim.lidar import sensor_from_profile
from st3d_plugin.sim.scene import SceneConfig

FRAMES = 4


def _simulate(out: Path, *extra: str, sensor: str = "kitti_hdl64e", frames: int = FRAMES,
              seed: int = 7) -> int:
    return main(["simulate", "--sensor", sensor, "--frames", str(frames), "--output", str(out),
                 "--seed", str(seed), "--quiet", *extra])


def _files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim") / "kitti"
    assert _simulate(root) == 0
    return root


def _box_points(points: np.ndarray, box: np.ndarray, margin: float = 0.05) -> np.ndarray:
    rel = points[:, :3] - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    local = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1],
                             rel[:, 2]])
    return np.all(np.abs(local) <= box[3:6] / 2 + margin, axis=1)


def test_layout_parses_with_the_kitti_reader(kitti_root):
    train = (kitti_root / "ImageSets" / "train.txt").read_text().split()
    val = (kitti_root / "ImageSets" / "val.txt").read_text().split()
    assert train == ["000000", "000001", "000002"] and val == ["000003"]
    for frame in train + val:
        points = read_points(kitti_root / "training" / "velodyne" / f"{frame}.bin")
        ring = read_ring(kitti_root / "training" / "ring" / f"{frame}.npy")
        calib = read_calib(kitti_root / "training" / "calib" / f"{frame}.txt")
        annos = read_label(kitti_root / "training" / "label_2" / f"{frame}.txt")
        assert ring.dtype == np.uint8 and ring.shape == (points.shape[0],) and ring.max() < 64
        assert fov_mask(points, calib, (375, 1242)).all()  # FOV crop, as KITTI training
        assert set(annos["name"]) <= {"Car", "Pedestrian", "Cyclist"} and len(annos["name"])
        assert np.all(annos["bbox"][:, 2] > annos["bbox"][:, 0])
        assert np.all((annos["truncated"] >= 0) & (annos["truncated"] <= 1))
        assert set(np.unique(annos["occluded"])) <= {0.0, 1.0, 2.0}


def test_labels_round_trip_and_match_the_scene(kitti_root):
    sensor = sensor_from_profile("kitti_hdl64e")
    frame = render(frame_scene(SceneConfig(), 7, 1), sensor, 7, 1)
    annos = read_label(kitti_root / "training" / "label_2" / "000001.txt")
    calib = read_calib(kitti_root / "training" / "calib" / "000001.txt")
    boxes = boxes_camera_to_lidar(annos["location"], annos["dimensions"], annos["rotation_y"],
                                  calib)
    np.testing.assert_allclose(boxes[:, :6], frame.boxes[:, :6], atol=0.02)
    dyaw = (boxes[:, 6] - frame.boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dyaw).max() < 0.01


def test_every_visible_car_has_points_and_stands_on_the_ground(kitti_root):
    with_points, cars, on_ground = 0, 0, 0
    for frame in range(FRAMES):
        points = read_points(kitti_root / "training" / "velodyne" / f"{frame:06d}.bin")
        annos = read_label(kitti_root / "training" / "label_2" / f"{frame:06d}.txt")
        calib = read_calib(kitti_root / "training" / "calib" / f"{frame:06d}.txt")
        boxes = boxes_camera_to_lidar(annos["location"], annos["dimensions"],
                                      annos["rotation_y"], calib)
        for box, name, occluded in zip(boxes, annos["name"], annos["occluded"]):
            if name != "Car":
                continue
            inside = _box_points(points, box)
            cars += 1
            with_points += inside.any()
            distance = np.hypot(box[0], box[1])
            if occluded == 0 and distance < 50:
                assert inside.sum() >= 10, (frame, box)
            # the road just around the car (its lowest returns: the kerb side is raised) is at
            # the box's bottom face
            around = _box_points(points, box + np.r_[0, 0, 0, 3.0, 3.0, 0, 0], 0) & ~_box_points(
                points, box, 0.3) & (points[:, 2] < box[2] - box[5] / 2 + 0.3)
            if around.sum() >= 20:
                on_ground += 1
                assert np.percentile(points[around, 2], 10) == pytest.approx(box[2] - box[5] / 2,
                                                                      abs=0.1)
    assert cars >= 8 * FRAMES and with_points / cars >= 0.95 and on_ground >= 10


def test_difficulty_levels_are_all_present(kitti_root):
    heights, occluded, truncated = [], [], []
    for frame in range(FRAMES):
        annos = read_label(kitti_root / "training" / "label_2" / f"{frame:06d}.txt")
        heights += list(annos["bbox"][:, 3] - annos["bbox"][:, 1])
        occluded += list(annos["occluded"])
        truncated += list(annos["truncated"])
    heights, occluded, truncated = map(np.asarray, (heights, occluded, truncated))
    easy = (heights >= 40) & (occluded == 0) & (truncated <= 0.15)
    beyond_moderate = (heights < 25) | (occluded >= 2) | (truncated > 0.3)
    assert easy.any() and beyond_moderate.any() and (occluded == 1).any()


def test_same_seed_same_bytes_other_seed_differs(kitti_root, tmp_path):
    assert _simulate(tmp_path / "again") == 0
    assert _files(tmp_path / "again") == _files(kitti_root)
    assert _simulate(tmp_path / "other", seed=8, frames=1) == 0
    assert (tmp_path / "other/training/velodyne/000000.bin").read_bytes() != (
        kitti_root / "training/velodyne/000000.bin").read_bytes()


def test_workers_and_resume_give_the_same_bytes(kitti_root, tmp_path, capsys):
    root = tmp_path / "par"
    assert _simulate(root, "--workers", "2") == 0
    assert _files(root) == _files(kitti_root)
    (root / "training" / "label_2" / "000002.txt").unlink()
    (root / "training" / "velodyne" / "000003.bin").unlink()
    capsys.readouterr()
    assert _simulate(root) == 0
    assert "2 frames made, 2 reused" in capsys.readouterr().out
    assert _files(root) == _files(kitti_root)


def _break_frame(monkeypatch, bad: int) -> None:
    """Frame ``bad`` raises in ``render`` (also in forked workers); the others render as usual."""
    original = dataset.render

    def render_or_fail(scene, sensor, seed, index, *args, **kwargs):
        if index == bad:
            raise RuntimeError(f"ray cast diverged in frame {index}")
        return original(scene, sensor, seed, index, *args, **kwargs)

    monkeypatch.setattr(dataset, "render", render_or_fail)


@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_failing_frame_leaves_the_others_done_listed_and_resumable(kitti_root, tmp_path,
                                                                     capsys, monkeypatch,
                                                                     workers):
    root = tmp_path / "broken"
    _break_frame(monkeypatch, 2)
    assert _simulate(root, "--workers", workers) == 3
    out, err = capsys.readouterr()
    assert "3 frames made, 0 reused, 1 failed" in out
    assert "1 of 4 frames failed" in err
    assert "frame 000002: RuntimeError: ray cast diverged in frame 2" in err
    made = {p.name for p in (root / "training" / "velodyne").glob("*.bin")}
    assert made == {"000000.bin", "000001.bin", "000003.bin"}
    assert not (root / "ImageSets").exists()  # the completion marker: not a finished dataset
    monkeypatch.undo()
    assert _simulate(root) == 0
    assert "1 frames made, 3 reused" in capsys.readouterr().out
    assert _files(root) == _files(kitti_root)


def test_fail_fast_stops_at_the_failing_frame(tmp_path, monkeypatch):
    root = tmp_path / "broken"
    _break_frame(monkeypatch, 1)
    with pytest.raises(RuntimeError, match="ray cast diverged in frame 1"):
        _simulate(root, "--fail-fast")
    assert [p.name for p in (root / "training" / "velodyne").glob("*.bin")] == ["000000.bin"]
    assert not (root / "ImageSets").exists()


def test_a_rerun_that_fails_removes_stale_split_files(kitti_root, tmp_path, monkeypatch, capsys):
    root = tmp_path / "copy"
    assert _simulate(root) == 0
    (root / "training" / "label_2" / "000003.txt").unlink()
    _break_frame(monkeypatch, 3)
    assert _simulate(root) == 3
    assert not (root / "ImageSets" / "train.txt").exists()
    assert "frame 000003: RuntimeError" in capsys.readouterr().err


def test_a_preset_with_a_failing_frame_is_not_marked_usable(tmp_path, monkeypatch, capsys):
    argv = ["simulate", "--preset", "kitti_like", "--size", "tiny", "--data-dir", str(tmp_path),
            "--quiet"]
    _break_frame(monkeypatch, 4)
    assert main(argv) == 3
    assert "frame 000004: RuntimeError" in capsys.readouterr().err
    root = tmp_path / "kitti_like" / "tiny"
    assert not (root / "manifest.json").exists()
    assert len(list((root / "source" / "training" / "velodyne").glob("*.bin"))) == 5
    monkeypatch.undo()
    assert main(argv) == 0 and (root / "manifest.json").is_file()


@pytest.fixture(scope="module")
def full_sweeps(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("full")
    roots = {}
    for name in ("kitti_hdl64e", "nuscenes_hdl32e", "vlp16"):
        roots[name] = base / name
        assert _simulate(roots[name], "--crop", "none", sensor=name, frames=2) == 0
    return roots


def _stats(root: Path, capsys, *extra: str) -> dict:
    capsys.readouterr()
    assert main(["beams", "stats", str(root), "--format", "kitti", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.mark.parametrize("name", ["kitti_hdl64e", "nuscenes_hdl32e", "vlp16"])
def test_beams_stats_match_the_profile(full_sweeps, capsys, name):
    profile = load_profile(name)
    stats = _stats(full_sweeps[name], capsys, "--beams", str(profile.beams))
    assert stats["beams"] == profile.beams
    np.testing.assert_allclose(stats["vfov_deg"], profile.vfov_deg, atol=0.6)
    steps = sensor_from_profile(name).azimuth_steps
    assert 0.6 * steps < stats["points_per_beam"] <= steps


def test_kitti_points_per_beam_near_the_profile(full_sweeps, capsys):
    stats = _stats(full_sweeps["kitti_hdl64e"], capsys)
    assert stats["points_per_beam"] == pytest.approx(load_profile("kitti_hdl64e").points_per_beam,
                                                     rel=0.1)


@pytest.mark.parametrize("name", ["kitti_hdl64e", "nuscenes_hdl32e", "vlp16"])
def test_default_labeller_agrees_with_ring_sidecar(full_sweeps, name):
    beams = load_profile(name).beams
    for frame in range(2):
        points = read_points(full_sweeps[name] / "training" / "velodyne" / f"{frame:06d}.bin")
        ring = read_ring(full_sweeps[name] / "training" / "ring" / f"{frame:06d}.npy")
        assert np.mean(label_beams(points, beams) == ring) >= 0.99


def test_sector_crop_keeps_every_laser_for_the_labeller(tmp_path):
    root = tmp_path / "sector"
    assert _simulate(root, "--crop", "sector", frames=2, seed=3) == 0
    for frame in range(2):
        points = read_points(root / "training" / "velodyne" / f"{frame:06d}.bin")
        ring = read_ring(root / "training" / "ring" / f"{frame:06d}.npy")
        assert np.unique(ring).size == 64
        assert np.abs(np.arctan2(points[:, 1], points[:, 0])).max() < np.radians(55)
        assert np.mean(label_beams(points, 64) == ring) >= 0.99


def test_full_sweep_is_in_kitti_raw_order(full_sweeps):
    # the sidecar equals the toolkit's reference rings for raw KITTI order, point for point
    root = full_sweeps["kitti_hdl64e"]
    points = read_points(root / "training" / "velodyne" / "000000.bin")
    ring = read_ring(root / "training" / "ring" / "000000.npy")
    assert np.unique(ring).size == 64
    np.testing.assert_array_equal(kitti_raw_order_rings(points), ring)


def test_one_scene_several_sensors_same_labels():
    scene = frame_scene(SceneConfig(), 3, 0)
    frames = {name: render(scene, sensor_from_profile(name), 3, 0)
              for name in ("kitti_hdl64e", "waymo_top", "vlp16")}
    names = {k: list(f.annos["name"]) for k, f in frames.items()}
    assert names["kitti_hdl64e"] == names["waymo_top"] == names["vlp16"]
    np.testing.assert_allclose(frames["kitti_hdl64e"].annos["bbox"], frames["vlp16"].annos["bbox"])
    # boxes are in each LiDAR's own frame: they differ only by the mount heights
    dz = frames["kitti_hdl64e"].boxes[:, 2] - frames["waymo_top"].boxes[:, 2]
    np.testing.assert_allclose(dz, 2.1 - 1.73)
    assert frames["vlp16"].points.shape[0] < frames["kitti_hdl64e"].points.shape[0] / 3
    assert Camera().half_fov() == pytest.approx(np.arctan(632.44 / 721.54), abs=1e-3)


@pytest.mark.parametrize("argv, message", [
    (["--sensor", "kitti_hdl64e", "--frames", "0", "--output", "X"], "frames=0"),
    (["--sensor", "nope", "--frames", "1", "--output", "X"], "unknown sensor profile"),
    (["--sensor", "kitti_hdl64e", "--frames", "1", "--output", "X", "--seed", "-1"], "seed=-1"),
    (["--sensor", "kitti_hdl64e", "--frames", "1", "--output", "X", "--workers", "0"],
     "workers=0"),
    (["--sensor", "kitti_hdl64e", "--frames", "2", "--output", "X", "--val-fraction", "1.5"],
     "val_fraction=1.5"),
    (["--sensor", "kitti_hdl64e", "--frames", "2"], "give --preset NAME, or all of"),
    (["--preset", "kitti_like", "--sensor", "vlp16"], "cannot be combined"),
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--preset", "kitti_like", "--crop", "none"], "cannot be combined"),
    (["--sensor", "vlp16", "--frames", "1", "--output", "X", "--size", "tiny"], "--preset only"),
    (["--preview", "X"], "--preview needs --sensor"),
    (["--preview", "X", "--sensor", "vlp16", "--frames", "2"], "cannot be combined"),
    (["--preset", "kitti_like", "--fail-fast"], "--fail-fast applies to"),
])
def test_bad_arguments(tmp_path, capsys, argv, message):
    argv = [str(tmp_path / a) if a == "X" else a for a in argv]
    assert main(["simulate", *argv, "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "X").exists()
