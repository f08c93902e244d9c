"""Tilted spin axes (issue 15, item 3): a sweep pitched or rolled by up to 5 degrees, as data
stored in a vehicle frame is, labels as well as the level sweep (within 0.005 agreement)."""
from __future__ import annotations

import numpy as np
import pytest

from st3d_plugin.beams.labelling import OffsetLineBeams, label_beams
from st3d_plugin.beams.pointio import read_points
from st3d_plugin.beams.rings import agreement, kitti_raw_order_rings

TILTS = [(1, 0), (-1, 0), (3, 0), (-3, 0), (5, 0), (-5, 0),
         (0, 1), (0, -1), (0, 3), (0, -3), (0, 5), (0, -5), (3, -4)]


def tilted(points: np.ndarray, pitch: float, roll: float) -> np.ndarray:
    """The sweep rotated about the sensor origin: roll about x, then pitch about y (degrees)."""
    p, r = np.radians(pitch), np.radians(roll)
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    out = points.copy()
    out[:, :3] = (points[:, :3].astype(np.float64) @ (Ry @ Rx).T).astype(points.dtype)
    return out


@pytest.fixture(scope="module")
def sim_sweep():
    from st3d_plugin.sim.lidar import scan, sensor_from_profile
    from st3d_plugin.sim.scene import SceneConfig, generate_scene

    sensor = sensor_from_profile("kitti_hdl64e")
    scene = generate_scene(SceneConfig(), np.random.default_rng(3))
    points, ring = scan(scene, sensor, np.random.default_rng(0))
    perm = np.random.default_rng(1).permutation(len(points))
    return points[perm], ring[perm].astype(np.int64)


def _score(points, ring, beams, keep=None, tilt=None):
    keep = np.ones(len(points), bool) if keep is None else keep
    return agreement(label_beams(points, beams, tilt=tilt)[keep], ring[keep])


def test_a_level_sweep_keeps_its_labels_and_no_rotation(sim_sweep):
    points, ring = sim_sweep
    assert OffsetLineBeams(64).fit(points).rotation_ is None


def test_a_zero_or_absent_tilt_changes_nothing(sim_sweep):
    points, ring = sim_sweep
    base = label_beams(points, 64)
    np.testing.assert_array_equal(label_beams(points, 64, tilt=(0.0, 0.0)), base)
    assert OffsetLineBeams(64, tilt=(0, 0)).fit(points).rotation_ is None


@pytest.mark.parametrize("pitch,roll", TILTS)
def test_simulated_tilted_sweep_with_its_mount_labels_like_the_level_one(sim_sweep, pitch, roll):
    points, ring = sim_sweep
    level = _score(points, ring, 64)
    got = _score(tilted(points, pitch, roll), ring, 64, tilt=(roll, pitch))
    assert abs(got - level) <= 0.005, (got, level)


def test_a_fitted_model_keeps_its_mount_for_later_frames(sim_sweep):
    from st3d_plugin.beams.labelling import fit_beam_model

    points, ring = sim_sweep
    frame = tilted(points, 3, -2)
    model = fit_beam_model([frame], 64, tilt=(-2, 3), n_init=1)
    assert agreement(label_beams(frame, 64, model=model), ring) >= 0.995


@pytest.mark.parametrize("bad", ["level", (1.0,), (0.0, np.nan), (0.0, 60.0)])
def test_a_bad_tilt_is_refused_by_name(sim_sweep, bad):
    from st3d_plugin.errors import InputError

    with pytest.raises(InputError, match="tilt="):
        label_beams(sim_sweep[0], 64, tilt=bad)
    with pytest.raises(InputError, match="tilt="):
        label_beams(sim_sweep[0], 64, "kmeans", tilt=(1.0, 0.0))


@pytest.fixture(scope="module")
def real(kitti_sweeps, nuscenes_sweeps):
    from test_beams_labelling import ring_labels

    pts = read_points(kitti_sweeps[0], "kitti")
    out = [("kitti", pts, kitti_raw_order_rings(pts), None, 64)]
    pts = read_points(nuscenes_sweeps[0], "nuscenes")
    out.append(("nuscenes", pts, ring_labels(pts, "nuscenes"),
                np.hypot(pts[:, 0], pts[:, 1]) > 3.0, 32))
    return out


@pytest.mark.parametrize("pitch,roll", TILTS)
def test_real_tilted_sweeps_with_their_mount_label_like_the_level_ones(real, pitch, roll):
    for name, pts, ring, keep, beams in real:
        level = _score(pts, ring, beams, keep)
        got = _score(tilted(pts, pitch, roll), ring, beams, keep, tilt=(roll, pitch))
        assert abs(got - level) <= 0.005, (name, pitch, roll, got, level)


def test_cli_label_takes_the_mount_tilt(sim_sweep, tmp_path, capsys):
    from st3d_plugin.beams.pointio import write_points
    from st3d_plugin.cli.main import main

    points, ring = sim_sweep
    scan = tmp_path / "000000.bin"
    write_points(scan, tilted(points, 0, 3))
    out = tmp_path / "labels.npy"
    assert main(["beams", "label", str(scan), "--beams", "64", "--tilt", "3,0",
                 "--output", str(out)]) == 0
    assert agreement(np.load(out), ring) >= 0.995
    with pytest.raises(SystemExit):
        main(["beams", "label", str(scan), "--beams", "64", "--tilt", "3", "--output", str(out)])
    assert "ROLL,PITCH" in capsys.readouterr().err


def _table(with_mount: bool = True) -> None:
    """``python tests/test_beams_tilt.py [--without-mount]``: agreement of the level sweep and
    of each tilted copy, labelled with the mount's roll/pitch (or, as before the option, as if
    level), on the real
    sweeps (points shuffled, seed 0) and the simulated HDL-64E sweep of the tests."""
    import sys
    from pathlib import Path

    from test_beams_labelling import ring_labels

    sys.path.insert(0, str(Path(__file__).parent))
    realdata = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
    sweeps = []
    for f in sorted((realdata / "kitti" / "training" / "velodyne").glob("*.bin")):
        pts = read_points(f, "kitti")
        sweeps.append((f.stem, pts, kitti_raw_order_rings(pts), np.ones(len(pts), bool), 64))
    for f in sorted((realdata / "nuscenes").glob("*.pcd.bin")):
        pts = read_points(f, "nuscenes")
        sweeps.append(("nuScenes", pts, ring_labels(pts, "nuscenes"),
                       np.hypot(pts[:, 0], pts[:, 1]) > 3.0, 32))
    points, ring = sim_sweep.__wrapped__()
    sweeps.append(("sim HDL-64E", points, ring, np.ones(len(points), bool), 64))
    cases = TILTS + [(-5, 5)]
    print("sweep", "level", *(f"p{p:+d}r{r:+d}" for p, r in cases), sep=" | ")
    for name, pts, ring, keep, beams in sweeps:
        perm = np.random.default_rng(0).permutation(len(pts))
        pts, ring, keep = pts[perm], ring[perm], keep[perm]
        row = [_score(pts, ring, beams, keep)]
        for pitch, roll in cases:
            row.append(_score(tilted(pts, pitch, roll), ring, beams, keep,
                              tilt=(roll, pitch) if with_mount else None))
        print(name, *(f"{a:.4f}" for a in row), sep=" | ", flush=True)


if __name__ == "__main__":
    import sys

    _table("--without-mount" not in sys.argv)
