"""Milliseconds to label one KITTI sweep with the default beam labeller, cold (fit + label, what
``label_beams(points, 64)`` does for a frame) and with a model fitted once (``model=``), and the
ratio of the cold time to a budget.

    OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python benchmarks/bench_label_one_sweep.py \\
        [--repeats 3] [--budget-ms 1000] [--check]

The loose speed guard that sat in the unit suite (tests/test_beams_labelling.py,
``test_fitting_and_labelling_a_kitti_sweep_stays_fast``: the best of 3 cold calls under 1 s, on
the first real sweep, shuffled with seed 0) lives here now: a unit test should not fail because
the machine is loaded. ``--check`` exits 1 when the best cold call is over ``--budget-ms``.
Uses the KITTI sweeps in ../shared/realdata, or a synthetic 64-beam scan when that folder is
absent. benchmarks/bench_beam_labelling.py compares every method and the agreement.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from st3d_plugin.beams.labelling import fit_beam_model, label_beams
from st3d_plugin.beams.offset_lines import mount_rotation
from st3d_plugin.beams.pointio import read_points

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def sweeps(limit: int) -> list:
    """(name, points) of up to ``limit`` KITTI sweeps, or one synthetic 64-beam scan."""
    paths = sorted((REALDATA / "kitti" / "training" / "velodyne").glob("*.bin"))[:limit]
    if paths:
        return [(f"kitti/{path.name}", read_points(path, "kitti")) for path in paths]
    rng = np.random.default_rng(0)
    elevation = np.radians(np.linspace(-24.0, 2.5, 64))
    ring = np.repeat(np.arange(64), 1800)
    d = rng.uniform(4.0, 60.0, ring.size)
    phi = rng.uniform(-np.pi, np.pi, ring.size)
    z = d * np.tan(elevation[ring]) + np.where(ring < 32, 0.12, 0.2)
    points = np.c_[d * np.cos(phi), d * np.sin(phi), z, np.zeros(ring.size)]
    return [("synthetic-64", points.astype(np.float32))]


def times_ms(fn, repeats: int) -> list:
    fn()  # warm-up: imports, caches
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append((time.perf_counter() - start) * 1e3)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sweeps", type=int, default=1, help="KITTI sweeps to time")
    parser.add_argument("--budget-ms", type=float, default=1000.0,
                        help="the cold call's budget (the unit suite asserted 1 s)")
    parser.add_argument("--check", action="store_true", help="exit 1 when over the budget")
    parser.add_argument("--tilt", default=None, metavar="ROLL,PITCH",
                        help="also time the cold call on each sweep turned by this mount (degrees) "
                        "and labelled with tilt=(ROLL, PITCH)")
    args = parser.parse_args()
    tilt = None if args.tilt is None else tuple(float(v) for v in args.tilt.split(","))
    over = []
    for name, raw in sweeps(args.sweeps):
        points = raw[np.random.default_rng(0).permutation(len(raw))]  # no raw order to use
        cold = times_ms(lambda: label_beams(points, 64, source=name), args.repeats)
        model = fit_beam_model([points], 64)
        reuse = times_ms(lambda: label_beams(points, 64, model=model, source=name), args.repeats)
        best = min(cold)
        extra = {}
        if tilt is not None:  # data = R^T level for the mount's R (data frame -> level frame)
            turned = points.copy()
            turned[:, :3] = points[:, :3] @ mount_rotation(tilt).astype(points.dtype)
            tilted = times_ms(lambda: label_beams(turned, 64, source=name, tilt=tilt),
                              args.repeats)
            extra = {"tilt": list(tilt),
                     "tilted_cold_median_ms": round(statistics.median(tilted), 1)}
        print(json.dumps({"sweep": name, "points": len(points), **extra,
                          "cold_min_ms": round(best, 1),
                          "cold_median_ms": round(statistics.median(cold), 1),
                          "reuse_median_ms": round(statistics.median(reuse), 1),
                          "cold_over_reuse": round(statistics.median(cold)
                                                   / max(statistics.median(reuse), 1e-9), 2),
                          "cold_over_budget": round(best / args.budget_ms, 3)}))
        if best > args.budget_ms:
            over.append(name)
    if over and args.check:
        print(f"over the {args.budget_ms:g} ms budget: {over}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
