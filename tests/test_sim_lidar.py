"""The simulated sensor: profile SIMULATION blocks, per-laser geometry, noise and culling."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from st3d_plugin.beams.profiles import available_profiles, load_profile
from st3d_plugin.errors import InputError
from st3d_plugin.sim.lidar import scan, sensor_from_profile
from st3d_plugin.sim.raycast import Scene
from st3d_plugin.sim.scene import SceneConfig, generate_scene

# The profiles the docs and the sim presets name; every profile shipped is tested, these included.
DOCUMENTED = ("kitti_hdl64e", "waymo_top", "nuscenes_hdl32e", "vlp16")


def test_the_documented_profiles_ship():
    assert set(DOCUMENTED) <= set(available_profiles())


@pytest.mark.parametrize("name", available_profiles())
def test_every_profile_builds_a_sensor_matching_its_header(name):
    profile = load_profile(name)
    sensor = sensor_from_profile(profile)
    assert sensor.beams == profile.beams
    assert np.all(np.diff(sensor.elevation) > 0)
    low, high = np.degrees(sensor.elevation[[0, -1]])
    assert abs(low - profile.vfov_deg[0]) < 2.0 and abs(high - profile.vfov_deg[1]) < 2.0


@pytest.mark.parametrize("name", available_profiles())
def test_every_built_in_profile_is_simulable(name):
    """Each configs/sensors/*.yaml has a SIMULATION block that scans: its downward lasers hit a
    flat ground in front of the sensor."""
    sensor = sensor_from_profile(name)
    points, ring = scan(_flat_world(), sensor, np.random.default_rng(0), (-0.2, 0.2))
    assert points.shape[0] == ring.shape[0] > 0
    assert points.dtype == np.float32 and points.shape[1] == 4
    assert ring.max() < sensor.beams and np.all(sensor.elevation[ring] < 0)


def test_hdl64e_table_has_two_blocks_not_a_linspace():
    sensor = sensor_from_profile("kitti_hdl64e")
    spacing = np.degrees(np.diff(sensor.elevation))
    assert spacing[:31].mean() == pytest.approx(0.515, abs=0.03)  # lower block
    assert spacing[32:].mean() == pytest.approx(0.343, abs=0.03)  # upper block
    # vertical origin offsets of order 10 degree-metres, the upper block mounted higher
    c_deg_m = np.degrees(sensor.offset)
    assert 5 < c_deg_m.min() and c_deg_m.max() < 15 and sensor.offset[40] > sensor.offset[10]


def _flat_world() -> Scene:
    return Scene(ground_z0=0.0, ground_slope=(0.0, 0.0), ground_reflectivity=0.2)


def test_ground_ring_range_matches_geometry():
    sensor = sensor_from_profile("kitti_hdl64e")
    points, ring = scan(_flat_world(), sensor, np.random.default_rng(0))
    d = np.hypot(points[:, 0], points[:, 1])
    # laser k meets flat ground at d = (H + h_k) / tan(-theta_k); range noise is 2 cm
    expected = (sensor.mount_height + sensor.offset[ring]) / np.tan(-sensor.elevation[ring])
    assert np.median(np.abs(d - expected)) < 0.03
    assert np.abs(points[:, 2] + sensor.mount_height).max() < 0.1
    # lasers aimed above the horizon, or meeting the ground beyond max range, see only sky
    down = sensor.elevation < 0
    reach = np.full(sensor.beams, np.inf)
    reach[down] = (sensor.mount_height + sensor.offset[down]) / np.sin(-sensor.elevation[down])
    np.testing.assert_array_equal(np.unique(ring), np.flatnonzero(reach < sensor.max_range))


def test_points_lie_on_their_laser_line():
    # z / d = tan(theta_k) + h_k / d holds exactly for every return (noise moves along the ray)
    sensor = sensor_from_profile("kitti_hdl64e")
    scene = generate_scene(SceneConfig(), np.random.default_rng(3))
    points, ring = scan(scene, sensor, np.random.default_rng(4))
    d = np.hypot(points[:, 0], points[:, 1])
    predicted = np.tan(sensor.elevation[ring]) + sensor.offset[ring] / d
    assert np.abs(points[:, 2] / d - predicted).max() < 1e-4
    assert d.max() <= sensor.max_range and np.linalg.norm(points[:, :3], axis=1).min() > 2.0
    assert 0.0 <= points[:, 3].min() and points[:, 3].max() <= 1.0


def test_dropout_and_window():
    sensor = sensor_from_profile("vlp16")
    points, _ = scan(_flat_world(), sensor, np.random.default_rng(0), (-0.5, 0.5))
    az = np.arctan2(points[:, 1], points[:, 0])
    assert az.min() >= -0.5 and az.max() <= 0.5
    fired = 8 * sensor.azimuth_steps / (2 * np.pi)  # 8 downward lasers over one radian
    assert points.shape[0] / fired == pytest.approx(1 - sensor.dropout, abs=0.02)


def _write_profile(tmp_path, simulation):
    raw = {"NAME": "custom", "BEAMS": 2, "VFOV_DEG": [-10, 0], "POINTS_PER_BEAM": 100,
           "SIMULATION": simulation}
    path = tmp_path / "custom.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


GOOD = {"MOUNT_HEIGHT_M": 1.7, "AZIMUTH_STEPS": 100, "RANGE_NOISE_M": 0.0, "DROPOUT": 0.0,
        "MIN_RANGE_M": 1.0, "MAX_RANGE_M": 50.0,
        "ELEVATION_BLOCKS": [{"LASERS": 2, "ELEVATION_DEG": [-10, 0],
                              "VERTICAL_OFFSET_M": [0, 0]}]}


def test_user_profile_path_works(tmp_path):
    sensor = sensor_from_profile(str(_write_profile(tmp_path, GOOD)))
    np.testing.assert_allclose(np.degrees(sensor.elevation), [-10, 0])


@pytest.mark.parametrize("change, message", [
    ({"BEAM_DIVERGENCE": 1}, "unknown SIMULATION keys \\['BEAM_DIVERGENCE'\\]"),
    ({"DROPOUT": 2.0}, "DROPOUT=2.0 should be"),
    ({"AZIMUTH_STEPS": 1.5}, "AZIMUTH_STEPS=1.5"),
    ({"MAX_RANGE_M": 0.5}, "MAX_RANGE_M"),
    ({"ELEVATION_BLOCKS": [{"LASERS": 3, "ELEVATION_DEG": [-10, 0],
                            "VERTICAL_OFFSET_M": [0, 0]}]}, "hold 3 lasers, BEAMS=2"),
    ({"ELEVATION_BLOCKS": [{"LASERS": 2, "ELEVATION_DEG": [0, -10],
                            "VERTICAL_OFFSET_M": [0, 0]}]}, "ascending"),
    ({"ELEVATION_BLOCKS": [{"LASERS": 2, "ELEVATION_DEG": [-10, 0]}]}, "lacks"),
])
def test_bad_simulation_block_names_the_file(tmp_path, change, message):
    path = _write_profile(tmp_path, {**GOOD, **change})
    with pytest.raises(InputError, match=message) as info:
        sensor_from_profile(str(path))
    assert str(path) in str(info.value)


def test_profile_without_simulation_block(tmp_path):
    path = tmp_path / "bare.yaml"
    path.write_text(yaml.safe_dump({"NAME": "bare", "BEAMS": 2, "VFOV_DEG": [-10, 0],
                                    "POINTS_PER_BEAM": 100}))
    with pytest.raises(InputError, match="no SIMULATION block"):
        sensor_from_profile(str(path))
