"""SensorLabeller: the default labeller fitted once per sensor, checked on every frame, refitted
on a frame it does not cover; deterministic, picklable for worker processes, used by the CLI."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from st3d_plugin.beams import labelling
from st3d_plugin.beams.labelling import label_beams
from st3d_plugin.beams.pointio import read_points, write_points
from st3d_plugin.beams.rings import agreement, kitti_raw_order_rings
from st3d_plugin.beams.sensor_labeller import SensorLabeller
from st3d_plugin.cli.main import main
from st3d_plugin.errors import InputError
from test_beams_labelling import synthetic_scan

OFFSETS = (0.2, -0.1)  # lasers' heights above the centre, lowest to highest beam (m)


def frames(n: int, **geometry) -> list:
    return [synthetic_scan(num_beams=16, points_per_beam=400, offsets=OFFSETS, seed=s,
                           **geometry) for s in range(n)]


@pytest.fixture()
def fit_calls(monkeypatch) -> list:
    calls = []
    original = labelling.OffsetLineBeams.fit

    def counting(self, points, source="points"):
        calls.append(source)
        return original(self, points, source)

    monkeypatch.setattr(labelling.OffsetLineBeams, "fit", counting)
    return calls


def test_one_fit_labels_every_frame_of_the_sensor(fit_calls):
    scans = frames(4)
    labeller = SensorLabeller(16, reference=lambda: scans[0][0], reference_name="f0")
    for points, ring in scans:
        np.testing.assert_array_equal(labeller.labels(points, source="f"), ring)
    assert fit_calls == ["f0"] and labeller.refits == 0
    assert labeller.model.coverage(scans[1][0]) > 0.95


def test_a_frame_of_another_geometry_gets_a_fit_of_its_own(fit_calls):
    scans = frames(1)
    other, ring = synthetic_scan(num_beams=16, points_per_beam=400, offsets=(-0.3, 0.3), seed=5)
    labeller = SensorLabeller(16, reference=lambda: scans[0][0], reference_name="f0")
    assert labeller.model.coverage(other) < 0.9  # the reference lines do not describe it
    np.testing.assert_array_equal(labeller.labels(other, seed=3, source="other.bin"), ring)
    assert labeller.refits == 1 and fit_calls == ["f0", "other.bin"]


def test_other_methods_and_no_reference_label_each_frame_alone(fit_calls):
    points, _ = frames(1)[0]
    kmeans = SensorLabeller(16, "kmeans", reference=lambda: points)
    assert not kmeans.fits_once and kmeans.describe() == {"method": "kmeans", "fit": "per frame"}
    np.testing.assert_array_equal(kmeans.labels(points), label_beams(points, 16, "kmeans"))
    alone = SensorLabeller(16)
    labels = alone.labels(points, seed=2, source="f.bin")
    assert fit_calls == ["f.bin"]  # no reference: a fit per frame, as label_beams
    np.testing.assert_array_equal(labels, label_beams(points, 16, seed=2))
    with pytest.raises(ValueError, match="fits no model"):
        alone.model


def test_labels_are_deterministic_and_survive_pickling():
    scans = frames(2)
    first = SensorLabeller(16, reference=lambda: scans[0][0]).fit()
    copy = pickle.loads(pickle.dumps(SensorLabeller(16, reference=scans[0][0].copy)))
    np.testing.assert_array_equal(first.labels(scans[1][0]), copy.labels(scans[1][0]))


def test_bad_frames_are_still_rejected_by_name():
    scans = frames(1)
    labeller = SensorLabeller(16, reference=lambda: scans[0][0]).fit()
    bad = scans[0][0].copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="scan.bin: 1 points have NaN"):
        labeller.labels(bad, source="scan.bin")
    with pytest.raises(InputError, match="tiny.bin: .*fewer than num_beams=16"):
        labeller.labels(scans[0][0][:5], source="tiny.bin")


def test_real_kitti_sweeps_fit_once_and_a_remounted_sensor_is_refitted(kitti_sweeps):
    if len(kitti_sweeps) < 3:
        pytest.skip("needs the three KITTI sweeps")
    sweeps = [read_points(p) for p in kitti_sweeps]
    labeller = SensorLabeller(64, reference=lambda: sweeps[0], reference_name=kitti_sweeps[0].name)
    for path, points in zip(kitti_sweeps[1:], sweeps[1:]):
        assert agreement(labeller.labels(points), kitti_raw_order_rings(points)) >= 0.995, path.name
    assert labeller.refits == 0
    raised = sweeps[1].copy()  # the same scan from a sensor mounted 5 cm higher
    raised[:, 2] -= 0.05
    labels = labeller.labels(raised)
    assert labeller.refits == 1
    assert agreement(labels, kitti_raw_order_rings(sweeps[1])) >= 0.995


def test_downsample_fits_the_folder_once_and_records_it(capsys, tmp_path, fit_calls):
    folder = tmp_path / "scans"
    folder.mkdir()
    for i, (points, _) in enumerate(frames(3)):
        write_points(folder / f"{i:06d}.bin", points)
    other, _ = synthetic_scan(num_beams=16, points_per_beam=400, offsets=(-0.3, 0.3), seed=9)
    write_points(folder / "000003.bin", other)
    out = tmp_path / "out"
    code = main(["beams", "downsample", str(folder), "--beams", "16", "--mode", "16*",
                 "--output", str(out), "--workers", "1", "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0 and "1 frames were not covered by the beam model of 000000.bin" in printed
    assert len(fit_calls) == 2  # the reference, and the frame of the other geometry
    labelling_entry = json.loads((out / "beams_manifest.json").read_text())["labelling"]
    assert labelling_entry == {"method": "default", "fit": "once", "reference": "000000.bin",
                               "min_coverage": 0.9}
