"""Beam labelling: every method on a synthetic scan, label order, errors, real sweeps over
several shuffles, and the fit-once / label-later path."""
from __future__ import annotations


import numpy as np
import pytest

from st3d_plugin.beams.geometry import zenith
from st3d_plugin.beams.labelling import (METHOD_ALIASES, METHODS, KMeansBeams, OffsetLineBeams,
                                         fit_beam_model, label_beams)
from st3d_plugin.beams.line_table import NearestLineTable
from st3d_plugin.beams.pointio import read_points, ring_labels
from st3d_plugin.beams.rings import agreement, kitti_raw_order_rings
from st3d_plugin.errors import InputError


def synthetic_scan(num_beams=32, points_per_beam=600, offsets=(0.0, 0.0), axis=(0.0, 0.0),
                   seed=0):
    """A spinning LiDAR: evenly spaced elevations, lasers h_k above the centre, spin axis
    shifted by ``axis`` from the frame origin. Returns (points, true ring, 0 = lowest)."""
    rng = np.random.default_rng(seed)
    elev = np.radians(np.linspace(-24.0, 4.0, num_beams))
    h = np.linspace(offsets[0], offsets[1], num_beams)
    ring = np.repeat(np.arange(num_beams), points_per_beam)
    phi = rng.uniform(-np.pi, np.pi, ring.size)
    d = rng.uniform(4.0, 60.0, ring.size)
    z = d * np.tan(elev[ring]) + h[ring] + rng.normal(0.0, 0.002, ring.size)
    pts = np.c_[d * np.cos(phi) + axis[0], d * np.sin(phi) + axis[1], z, np.ones(ring.size)]
    return pts.astype(np.float32), ring


@pytest.mark.parametrize("cell", [0.002, 0.02, 0.2])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_line_table_assigns_the_nearest_line_of_each_band(cell, dtype):
    """The cell lookup (one comparison, searchsorted where a cell holds several boundaries)
    equals a brute-force nearest line at each band's centre: crossing lines, near-duplicates,
    points beyond the table's zenith range and at the sensor."""
    rng = np.random.default_rng(7)
    a = np.sort(rng.uniform(-0.4, 0.1, 40))
    a[5] = a[6] + 1e-4  # two lines closer than any cell
    b = rng.uniform(-0.3, 0.3, 40)
    u_c, n_bands = 1 / 3.0, 32
    table = NearestLineTable(a, b, u_c, -0.35, 0.05, cell, n_bands=n_bands)
    u = np.r_[rng.uniform(0.0, 0.5, 5000), 1e3, 0.0].astype(dtype)
    v = np.r_[rng.uniform(-0.6, 0.3, 5000), 0.0, -0.1].astype(dtype)
    band = np.minimum((u / (u + u_c) * n_bands).astype(np.int64), n_bands - 1)
    t = (band + 0.5) / n_bands
    values = a[None, :] + (u_c * t / (1 - t))[:, None] * b[None, :]
    dist = np.abs(v.astype(np.float64)[:, None] - values)
    got = table.assign(u, v)
    best = dist.min(1)
    # exact up to ties between two equally near lines
    np.testing.assert_allclose(dist[np.arange(u.size), got], best, rtol=0, atol=1e-6)


def test_line_table_compares_float32_points_as_exactly_as_float64():
    """float32 points are compared with the largest float32 at or below each cell's lowest
    boundary instead of being cast to float64: the same answer for every float32 value, also
    one float32 step either side of a boundary."""
    rng = np.random.default_rng(11)
    a, b = np.sort(rng.uniform(-0.4, 0.1, 40)), rng.uniform(-0.3, 0.3, 40)
    table = NearestLineTable(a, b, 1 / 3.0, -0.35, 0.05, 0.004, n_bands=16)
    cells = np.flatnonzero(np.isfinite(table.lowest))
    low, low32 = table.lowest[cells], table.lowest32()[cells]
    near = low.astype(np.float32)
    for v in (near, np.nextafter(near, np.float32(1)), np.nextafter(near, np.float32(-1))):
        np.testing.assert_array_equal(low32 < v, low < v.astype(np.float64))
    assert np.isinf(table.lowest32()[np.isinf(table.lowest)]).all()


@pytest.mark.parametrize("method", ["offset_lines", "kmeans", "uniform"])
def test_methods_recover_an_ideal_scan(method):
    pts, ring = synthetic_scan()
    labels = label_beams(pts, 32, method)
    assert labels.dtype == np.int64 and labels.shape == ring.shape
    assert agreement(labels, ring) > 0.999


def test_ring_method_returns_the_ring_column():
    pts, ring = synthetic_scan(num_beams=8, points_per_beam=50)
    np.testing.assert_array_equal(label_beams(pts, 8, "ring", ring=ring.astype(np.float32)), ring)


def test_offset_lines_handles_laser_offsets_and_a_shifted_axis():
    pts, ring = synthetic_scan(num_beams=64, points_per_beam=1500, offsets=(0.12, 0.2),
                               axis=(0.05, -0.2))
    assert agreement(label_beams(pts, 64), ring) > 0.99
    # the zenith-only baseline cannot: offsets shift a laser by beam spacings at short range
    assert agreement(label_beams(pts, 64, "kmeans"), ring) < 0.9


def test_label_order_and_input_order_are_kept():
    pts, ring = synthetic_scan(num_beams=16, points_per_beam=300)
    perm = np.random.default_rng(3).permutation(len(pts))
    for method in ("offset_lines", "kmeans", "uniform"):
        labels = label_beams(pts[perm], 16, method)
        np.testing.assert_array_equal(labels, ring[perm], err_msg=method)


def test_default_is_an_alias_of_offset_lines():
    assert METHOD_ALIASES["default"] == "offset_lines" and "offset_lines" in METHODS
    pts, _ = synthetic_scan(num_beams=8, points_per_beam=200)
    np.testing.assert_array_equal(label_beams(pts, 8), label_beams(pts, 8, "offset_lines"))


def test_kmeans_estimator_learns_sorted_centres():
    pts, _ = synthetic_scan(num_beams=4, points_per_beam=100)
    est = KMeansBeams(4, seed=0).fit(pts)
    np.testing.assert_allclose(np.degrees(est.centers_), np.linspace(-24.0, 4.0, 4), atol=0.05)


@pytest.mark.parametrize("kwargs, match", [
    (dict(num_beams=0), "num_beams=0 should be a positive integer"),
    (dict(num_beams=2.5), "num_beams=2.5 should be a positive integer"),
    (dict(num_beams=10_000), "fewer than num_beams=10000"),
    (dict(num_beams=16), "num_beams=16"),                 # 8 lasers cannot make 16 beams
    (dict(num_beams=8, method="nope"), "unknown beam labelling method 'nope'; known: .*kmeans"),
    (dict(num_beams=8, method="ring"), "needs the scan's ring column"),
])
def test_bad_input_raises_input_error_naming_the_source(kwargs, match):
    pts, _ = synthetic_scan(num_beams=8, points_per_beam=300)
    with pytest.raises(InputError, match=match) as err:
        label_beams(pts, **kwargs, source="scan.bin")
    if kwargs.get("method") != "nope":
        assert "scan.bin" in str(err.value)


@pytest.mark.parametrize("method", ["kmeans", "uniform"])
def test_zenith_methods_reject_more_beams_than_the_scan_supports(method):
    pts, _ = synthetic_scan(num_beams=8, points_per_beam=300)
    with pytest.raises(InputError, match="scan.bin"):
        label_beams(pts, 16, method, source="scan.bin")


def test_ring_values_are_validated():
    pts, ring = synthetic_scan(num_beams=8, points_per_beam=20)
    with pytest.raises(InputError, match=r"should lie in \[0, num_beams=8\)"):
        label_beams(pts, 8, "ring", ring=ring + 1)
    with pytest.raises(InputError, match="integers"):
        label_beams(pts, 8, "ring", ring=ring + 0.5)
    with pytest.raises(InputError, match="shape"):
        label_beams(pts, 8, "ring", ring=ring[:-1])


def test_nan_points_are_rejected():
    pts, _ = synthetic_scan(num_beams=8, points_per_beam=20)
    pts[5, 2] = np.nan
    with pytest.raises(InputError, match="scan.bin: 1 points have NaN"):
        label_beams(pts, 8, source="scan.bin")


def _real_sweeps(kitti_sweeps, nuscenes_sweeps):
    """(name, points, true ring, mask of scored points, beams) in raw order."""
    out = []
    for path in kitti_sweeps:
        pts = read_points(path, "kitti")
        out.append((path.name, pts, kitti_raw_order_rings(pts), np.ones(len(pts), bool), 64))
    for path in nuscenes_sweeps:
        pts = read_points(path, "nuscenes")
        keep = np.hypot(pts[:, 0], pts[:, 1]) > 3.0  # nearer: ego-vehicle returns
        out.append((path.name, pts, ring_labels(pts, "nuscenes"), keep, 32))
    return out


def _shuffled(sweep, seed):
    name, pts, ring, keep, beams = sweep
    perm = np.random.default_rng(seed).permutation(len(pts))
    return name, pts[perm], ring[perm], keep[perm], beams


@pytest.fixture(scope="module")
def real_sweeps(kitti_sweeps, nuscenes_sweeps):
    return _real_sweeps(kitti_sweeps, nuscenes_sweeps)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_default_agrees_with_the_true_ring_on_real_sweeps(real_sweeps, seed):
    """>= 99.5 % on every sweep (issue 15, item 2), for several shuffles and fit seeds (no
    point order is used)."""
    scores = {}
    for sweep in real_sweeps:
        name, pts, ring, keep, beams = _shuffled(sweep, seed)
        # the default labels every point (ego returns too); only the scored ones count
        labels = label_beams(pts, beams, seed=seed, source=name)
        scores[name] = agreement(labels[keep], ring[keep])
        # 0 = lowest: the median zenith of the scored points rises with the label
        rises = np.diff([np.median(zenith(pts[keep & (labels == k)])) for k in range(beams)])
        assert np.all(rises > 0), (name, np.flatnonzero(rises <= 0))
    low = {k: v for k, v in scores.items() if v < 0.995}
    assert not low, f"seed {seed}: default method below 99 % on {low}; all scores {scores}"


def test_default_beats_kmeans_on_real_sweeps(real_sweeps):
    for sweep in real_sweeps:
        name, pts, ring, keep, beams = _shuffled(sweep, 0)
        ours = agreement(label_beams(pts, beams)[keep], ring[keep])
        # K-Means gets the scan without the ego returns
        assert ours > agreement(label_beams(pts[keep], beams, "kmeans"), ring[keep]), name


@pytest.mark.parametrize("beams", [32, 16])
def test_default_on_fewer_beam_subsets_of_a_kitti_sweep(real_sweeps, beams):
    name, pts, ring, _, _ = _shuffled(real_sweeps[0], 0)
    step = 64 // beams
    keep = ring % step == 0  # every step-th laser: a sparser sensor with the same geometry
    labels = label_beams(pts[keep], beams, source=name)
    assert agreement(labels, ring[keep] // step) >= 0.995


def test_a_model_fitted_once_labels_later_frames(real_sweeps):
    kitti = [_shuffled(s, 1) for s in real_sweeps if s[4] == 64]
    if len(kitti) < 3:
        pytest.skip("needs the three KITTI sweeps")
    model = fit_beam_model([kitti[0][1]], 64)
    for name, pts, ring, _, _ in kitti[1:]:
        assert agreement(label_beams(pts, 64, model=model, source=name), ring) >= 0.995, name
    pooled = fit_beam_model([kitti[0][1], kitti[1][1]], 64, seed=3)
    assert agreement(pooled.predict(kitti[2][1]), kitti[2][2]) >= 0.995


def test_model_reuse_is_checked():
    pts, ring = synthetic_scan(num_beams=8, points_per_beam=300)
    model = fit_beam_model([pts], 8)
    np.testing.assert_array_equal(label_beams(pts, 8, model=model), ring)
    with pytest.raises(InputError, match="model has num_beams=8.*num_beams=16"):
        label_beams(pts, 16, model=model, source="scan.bin")
    with pytest.raises(InputError, match="method='kmeans' cannot use it"):
        label_beams(pts, 8, "kmeans", model=model)
    with pytest.raises(InputError, match="not fitted"):
        label_beams(pts, 8, model=OffsetLineBeams(8))
    with pytest.raises(InputError, match="no frames"):
        fit_beam_model([], 8)
    with pytest.raises(InputError, match=r"frames\[1\]: 1 points have NaN"):
        fit_beam_model([pts, np.r_[pts[:-1], np.full((1, 4), np.nan, np.float32)]], 8)
