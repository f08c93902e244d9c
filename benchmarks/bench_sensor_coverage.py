"""How well one sensor's fitted beam model covers other frames: the check ``SensorLabeller``
makes before it reuses the model on a frame (docs/beams_labelling.md).

    .venv/bin/python benchmarks/bench_sensor_coverage.py

On the real KITTI sweeps in ../shared/realdata: the coverage (fraction of points within a
quarter beam gap of their line) of a one-start model fitted on each sweep, on every sweep; then
of the three-start model of sweep 0 (``fit_beam_model``, what SensorLabeller fits) on sweep 1
moved as a remounted sensor would be (raised, pitched), and what a SensorLabeller then labels
there (agreement with the true ring, and whether it refitted).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from st3d_plugin.beams.labelling import OffsetLineBeams
from st3d_plugin.beams.pointio import read_points
from st3d_plugin.beams.rings import agreement, kitti_raw_order_rings
from st3d_plugin.beams.sensor_labeller import SensorLabeller

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def pitched(points: np.ndarray, degrees: float) -> np.ndarray:
    out = points.copy()
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    out[:, 0], out[:, 2] = c * points[:, 0] - s * points[:, 2], s * points[:, 0] + c * points[:, 2]
    return out


def raised(points: np.ndarray, metres: float) -> np.ndarray:
    out = points.copy()
    out[:, 2] -= metres  # the sensor sits higher, so every return is lower in its frame
    return out


def main() -> int:
    files = sorted((REALDATA / "kitti" / "training" / "velodyne").glob("*.bin"))
    if len(files) < 2:
        print(f"needs two or more KITTI sweeps under {REALDATA}", file=sys.stderr)
        return 1
    sweeps = [read_points(f) for f in files]
    print("one-start model fitted on (rows) -> coverage of (columns):", *[f.stem for f in files])
    for path, points in zip(files, sweeps):
        model = OffsetLineBeams(64).fit(points)
        print(f"  {path.stem}", " ".join(f"{model.coverage(other):.4f}" for other in sweeps))
    labeller = SensorLabeller(64, reference=lambda: sweeps[0], reference_name=files[0].name)
    rings = kitti_raw_order_rings(sweeps[1])
    print(f"SensorLabeller fitted on {files[0].stem}, frame {files[1].stem} moved:")
    print("  change          coverage  refitted  agreement")
    cases = [("none", sweeps[1])]
    cases += [(f"raised {cm} cm", raised(sweeps[1], cm / 100)) for cm in (2, 5, 10)]
    cases += [(f"pitched {deg} deg", pitched(sweeps[1], deg)) for deg in (0.2, 0.5, 1.0)]
    for name, points in cases:
        coverage = labeller.model.coverage(points)
        before = labeller.refits
        labels = labeller.labels(points, source=name)
        print(f"  {name:15s} {coverage:8.4f}  {'yes' if labeller.refits > before else 'no':8s}  "
              f"{agreement(labels, rings):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
