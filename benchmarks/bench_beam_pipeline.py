"""Milliseconds per frame for beam labelling + pseudo low-beam downsampling on one core.

The issue's budget: 25 ms per 120k-point sweep (default labeller, mode 16*). Runs on the real
KITTI sweeps in ../shared/realdata (or --data); prints one JSON line per frame and a summary.

    OMP_NUM_THREADS=1 python benchmarks/bench_beam_pipeline.py --repeats 20 [--reuse]

--reuse labels like the data loaders and ``st3d-ld beams downsample`` do: a ``SensorLabeller``
fits the default labeller once, on the first frame, and each frame costs a prediction plus
the check that the model covers it, instead of a fit.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, set before numpy starts its thread pools

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from st3d_plugin.beams.downsample import downsample_mask, frame_seed  # noqa: E402
from st3d_plugin.beams.labelling import label_beams  # noqa: E402
from st3d_plugin.beams.pointio import read_points  # noqa: E402
from st3d_plugin.beams.sensor_labeller import SensorLabeller  # noqa: E402

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
BUDGET_MS_PER_120K = 25.0


def time_frame(points: np.ndarray, seed: int, method: str, mode: str, repeats: int,
               labeller: SensorLabeller | None) -> tuple:
    """Median milliseconds of (labelling, downsampling) over ``repeats`` runs."""
    label_ms, down_ms = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        labels = (label_beams(points, 64, method, seed=seed) if labeller is None
                  else labeller.labels(points, seed=seed))
        t1 = time.perf_counter()
        downsample_mask(points, mode, 64, labels=labels, seed=seed)
        t2 = time.perf_counter()
        label_ms.append(1e3 * (t1 - t0))
        down_ms.append(1e3 * (t2 - t1))
    return float(np.median(label_ms)), float(np.median(down_ms))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REALDATA / "kitti" / "training" / "velodyne")
    parser.add_argument("--method", default="default")
    parser.add_argument("--mode", default="16*")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--reuse", action="store_true",
                        help="label with one model fitted on the first frame (SensorLabeller)")
    args = parser.parse_args()
    files = sorted(args.data.glob("*.bin"))
    if not files:
        print(f"no KITTI sweeps under {args.data}", file=sys.stderr)
        return 1
    per_120k = []
    labeller = (SensorLabeller(64, args.method, reference=lambda: read_points(files[0])).fit()
                if args.reuse else None)
    for path in files:
        points = read_points(path)
        lab, down = time_frame(points, frame_seed(path.name), args.method, args.mode,
                               args.repeats, labeller)
        scaled = (lab + down) * 120_000 / points.shape[0]
        per_120k.append(scaled)
        print(json.dumps({"frame": path.name, "points": int(points.shape[0]),
                          "label_ms": round(lab, 2), "downsample_ms": round(down, 2),
                          "total_ms": round(lab + down, 2), "ms_per_120k": round(scaled, 2)}))
    median = float(np.median(per_120k))
    print(json.dumps({"frames": len(files), "method": args.method, "reuse": args.reuse,
                      "mode": args.mode,
                      "repeats": args.repeats, "median_ms_per_120k": round(median, 2),
                      "budget_ms_per_120k": BUDGET_MS_PER_120K,
                      "within_budget": median <= BUDGET_MS_PER_120K,
                      "refits": None if labeller is None else labeller.refits}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
