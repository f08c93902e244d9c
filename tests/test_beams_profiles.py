"""The default labeller on every simulated profile and scene kind, shuffled (issue 15, item 2),
and scans missing lasers named by a profile's laser table (item 4), on simulated and real
sweeps. Scores are agreements with the simulator's true laser / the sweep's true ring."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from st3d_plugin.beams.label_checks import empty_beams
from st3d_plugin.beams.labelling import label_beams, label_with_profile
from st3d_plugin.beams.pointio import read_points
from st3d_plugin.beams.profiles import available_profiles
from st3d_plugin.beams.rings import agreement, kitti_raw_order_rings
from st3d_plugin.cli.main import main
from st3d_plugin.errors import InputError
from st3d_plugin.sim.close_range import SCENE_KINDS, simulated_sweep
from st3d_plugin.sim.lidar import sensor_from_profile

SPARSE = 20  # a laser with fewer returns in a sweep counts as missing (as in the benchmark)
# sweep 0 of every profile and scene, and later sweeps that failed before issue 15, item 2:
# an alias at two ranges (yard 1, narrow_street 7), sparse top lasers merged, named missing or
# refused (wide90_128_gradient yard 2, 3), ground rings without a firm neighbour (yard 7), and
# a laser of 29 returns merged into its neighbour's line, given back by the profile (road 5)
CASES = [(name, kind, 0) for name in available_profiles() for kind in SCENE_KINDS] + [
    ("irregular64_offsets", "yard", 1), ("kitti_hdl64e", "yard", 1), ("waymo_top", "yard", 1),
    ("waymo_top", "narrow_street", 7), ("kitti_hdl64e", "yard", 7),
    ("wide90_128_gradient", "yard", 2), ("wide90_128_gradient", "yard", 3),
    ("wide90_128_gradient", "road", 5)]


def _shuffled(points, ring, seed):
    perm = np.random.default_rng(seed).permutation(len(points))
    return points[perm], ring[perm]


@pytest.mark.parametrize("name, kind, seed", CASES)
def test_default_labeller_on_every_profile_and_scene(name, kind, seed):
    sensor = sensor_from_profile(name)
    points, ring = _shuffled(*simulated_sweep(sensor, kind, seed), seed)
    count = np.bincount(ring, minlength=sensor.beams)
    if np.any(count < SPARSE):  # upward lasers into the sky: named by the profile (item 4)
        out = label_with_profile(points, name, seed=seed)
        assert np.isin(np.flatnonzero(count == 0), out.missing).all()
        assert np.isin(out.missing, np.flatnonzero(count < SPARSE)).all(), out.missing
        labels = out.labels
    else:
        labels = label_beams(points, sensor.beams, seed=seed)
    score = agreement(labels, ring)
    assert score >= 0.995, f"{name} {kind} sweep {seed}: {score:.4f}"


@pytest.mark.parametrize("name, seed", [("wide90_32_uniform", 0), ("wide90_128_gradient", 1)])
def test_ultra_wide_sweeps_missing_sky_lasers_are_named(name, seed):
    """On a road the upward lasers of a 90-degree sensor see sky: the default labeller refuses
    the scan for num_beams (it shows fewer), the profile names the beams it holds."""
    sensor = sensor_from_profile(name)
    points, ring = _shuffled(*simulated_sweep(sensor, "road", seed), seed)
    absent = np.setdiff1d(np.arange(sensor.beams), ring)
    assert absent.size and absent.min() > sensor.beams // 2  # the top lasers
    with pytest.raises(InputError, match="sweep.bin: .*fewer than num_beams=.*--profile"):
        label_beams(points, sensor.beams, source="sweep.bin")
    out = label_with_profile(points, name, source="sweep.bin")
    np.testing.assert_array_equal(out.missing, absent)
    assert agreement(out.labels, ring) >= 0.995


def _blocked(points, ring, gone):
    keep = ~gone
    return _shuffled(points[keep], ring[keep], 1)


@pytest.mark.parametrize("what", ["top 4 and 4 in the middle", "bottom 3"])
def test_real_kitti_sweep_missing_lasers_keeps_their_indices(kitti_sweeps, what):
    """(Sweep 000001: on 000000 the fit of the HDL-64E's block boundary, rings 32-34, can go
    wrong, and the table check then refuses the scan; docs/beams_labelling.md.)"""
    points = read_points(kitti_sweeps[min(1, len(kitti_sweeps) - 1)], "kitti")
    ring = kitti_raw_order_rings(points)
    gone = ((ring >= 60) | ((ring >= 21) & (ring < 25)) if what.startswith("top")
            else ring < 3)
    points, ring = _blocked(points, ring, gone)
    out = label_with_profile(points, "kitti_hdl64e", seed=1)
    np.testing.assert_array_equal(out.missing, np.unique(np.flatnonzero(np.bincount(
        ring, minlength=64) == 0)))
    assert agreement(out.labels, ring) >= 0.999


def test_a_sparse_laser_merged_into_its_neighbour_is_given_back():
    """Returns on the lines of a laser table, labelled as a fit that merged laser 60 (30
    returns) into laser 59's line and saw nothing of laser 70 but 5 stray returns of laser 69
    near its line: laser 60 is given back, laser 70 stays missing (fewer than 10 returns)."""
    from st3d_plugin.beams.labelling import _recover_merged_lasers
    from st3d_plugin.beams.laser_table import laser_table
    from st3d_plugin.beams.profiles import load_profile

    table = laser_table(load_profile("wide90_128_gradient"), "wide90_128_gradient")
    a, b = table.lines()
    rng = np.random.default_rng(0)
    count = np.full(table.beams, 200)
    count[60], count[70] = 30, 0
    truth = np.repeat(np.arange(table.beams), count)
    u = rng.uniform(0.02, 0.2, truth.size)
    v = a[truth] + b[truth] * u + 0.01 * np.diff(a).min() * rng.standard_normal(truth.size)
    stray = np.flatnonzero(truth == 69)[:5]
    v[stray] = a[70] + b[70] * u[stray]
    labels = np.where(truth == 60, 59, truth)
    out = _recover_merged_lasers(labels, u, v, table)
    np.testing.assert_array_equal(out, truth)
    assert empty_beams(out, table.beams).tolist() == [70]
    np.testing.assert_array_equal(_recover_merged_lasers(truth, u, v, table), truth)


def test_a_full_sweep_is_labelled_as_by_label_beams(kitti_sweeps):
    points = read_points(kitti_sweeps[0], "kitti")
    points, _ = _shuffled(points, np.zeros(len(points)), 2)
    out = label_with_profile(points, "kitti_hdl64e", seed=2)
    np.testing.assert_array_equal(out.labels, label_beams(points, 64, seed=2))
    assert out.missing.size == 0


def test_refusals_say_why(tmp_path):
    sensor = sensor_from_profile("wide90_32_uniform")
    points, _ = simulated_sweep(sensor, "road", 0)
    with pytest.raises(InputError, match="sweep.bin: the scan's beam at .* matches no laser of "
                                         ".*kitti_hdl64e.yaml"):
        label_with_profile(points, "kitti_hdl64e", source="sweep.bin")
    bare = tmp_path / "bare.yaml"
    bare.write_text(yaml.safe_dump({"NAME": "bare", "BEAMS": 32, "VFOV_DEG": [-45, 45],
                                    "POINTS_PER_BEAM": 1024}))
    with pytest.raises(InputError, match=f"{bare}: has no SIMULATION.ELEVATION_BLOCKS"):
        label_with_profile(points, str(bare))
    with pytest.raises(InputError, match="sweep.bin: only 100 points lie beyond min_range"):
        label_with_profile(points[:100], "wide90_32_uniform", source="sweep.bin")


def test_cli_label_with_profile_lists_the_missing_beams(tmp_path, capsys):
    sensor = sensor_from_profile("wide90_32_uniform")
    points, ring = simulated_sweep(sensor, "road", 0)
    scan = tmp_path / "000000.bin"
    points.tofile(scan)
    out = tmp_path / "labels.npy"
    assert main(["beams", "label", str(scan), "--profile", "wide90_32_uniform", "--output",
                 str(out)]) == 0
    absent = np.setdiff1d(np.arange(32), ring)
    text = capsys.readouterr().out
    assert f"missing beams: {', '.join(map(str, absent))}" in text
    np.testing.assert_array_equal(np.load(out), ring)
    assert main(["beams", "label", str(scan), "--beams", "64", "--profile",
                 "wide90_32_uniform", "--output", str(out)]) == 2
    assert "--beams=64 differs from profile wide90_32_uniform's 32" in capsys.readouterr().err


def test_real_sweeps_with_a_blocked_sector(kitti_sweeps, nuscenes_sweeps):
    """An occluded azimuth sector (a mast, a neighbouring vehicle) leaves every laser fewer
    points; a laser left with none makes the scan one the default cannot label for num_beams,
    and it says so instead of labelling it wrong (the previous labeller: 0.23-0.99)."""
    from st3d_plugin.beams.pointio import ring_labels

    kitti = read_points(kitti_sweeps[min(1, len(kitti_sweeps) - 1)], "kitti")
    nusc = read_points(nuscenes_sweeps[0], "nuscenes")
    nusc_ring = ring_labels(nusc, "nuscenes")
    far = np.hypot(nusc[:, 0], nusc[:, 1]) > 3.0
    for points, ring, beams, sector in ((kitti, kitti_raw_order_rings(kitti), 64, (-60, 60)),
                                        (nusc[far], nusc_ring[far], 32, (0, 180))):
        phi = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
        keep = ~((phi > sector[0]) & (phi < sector[1]))
        pts, rr = _shuffled(points[keep], ring[keep], 0)
        assert agreement(label_beams(pts, beams), rr) >= 0.995
    phi = np.degrees(np.arctan2(nusc[far, 1], nusc[far, 0]))
    pts, rr = _shuffled(nusc[far][phi > 0], nusc_ring[far][phi > 0], 0)
    assert np.bincount(rr, minlength=32).min() == 0  # a laser with no return left
    with pytest.raises(InputError, match="half.bin: the scan shows 31 beams, fewer than "
                                         "num_beams=32.*--profile"):
        label_beams(pts, 32, source="half.bin")
