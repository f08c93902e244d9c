"""Issue 15's speed targets, both against scikit-learn's K-Means on the same machine in one run.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 taskset -c 1 \\
        .venv/bin/python benchmarks/bench_labeller_speed.py [--rounds 3] [--repeats 15]

1. Cold fit: ``label_beams(points, 64)`` (a fit plus labelling of every point, what a frame
   without a fitted model costs) on each KITTI sweep, points shuffled (seed 0), median and min of
   ``--repeats`` calls; the target is <= 10 ms for a 120k-point sweep on one core.
2. Folder: ``st3d-ld beams downsample FOLDER --mode 16* --workers 1 --quiet`` as a subprocess
   (``--workers N``: a pool instead), start-up included, on 45 HDL-64E sweeps in a temporary
   folder: copies of the KITTI sweeps, each turned about z by a multiple of 24 degrees and
   shuffled (simulated HDL-64E road sweeps, ``sim.close_range.simulated_sweep``, when
   ../shared/realdata is absent). The target is >= 60x faster than K-Means alone on them.
   Each round also times the command's start-up alone (``beams downsample --help``: the same
   imports, no frame), the floor under the folder's time: the output gives the ratio that the
   start-up alone allows and the milliseconds a frame that the target leaves after it.

K-Means is ``KMeansBeams(64)`` (1-D K-Means on zenith, today's ``n_init="auto"``), fit plus
predict, BLAS and OpenMP held to one thread (threadpoolctl), timed on ``--kmeans-frames`` of the
folder's sweeps; its 45-sweep time is their mean times 45. The rounds alternate the command,
K-Means and the cold fits, so that a machine whose speed drifts moves all three; the ratios are
of the medians over rounds, of wall clock and of CPU time (user + system: what a machine shared
with other work cannot inflate by making a process wait). The command runs with Python's
bytecode cache in the temporary folder (PYTHONPYCACHEPREFIX; the first, untimed run fills it),
as an installed package starts; ``--no-pycache`` times it compiling every module instead
(PYTHONDONTWRITEBYTECODE=1). ``--compare TREE`` also times another source tree's command.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from st3d_plugin.beams.labelling import KMeansBeams, label_beams
from st3d_plugin.beams.pointio import read_points

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_label_one_sweep import times_ms  # noqa: E402  (one timing loop for both)

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
FRAMES = 45
COLD_TARGET_MS = 10.0
FOLDER_TARGET_X = 60.0


def make_folder(folder: Path) -> str:
    """FRAMES HDL-64E sweeps in ``folder`` (KITTI .bin); returns where they came from."""
    paths = sorted((REALDATA / "kitti" / "training" / "velodyne").glob("*.bin"))
    if paths:
        sweeps = [np.fromfile(p, dtype=np.float32).reshape(-1, 4) for p in paths]
        what = f"{len(paths)} KITTI sweeps, turned and shuffled"
    else:
        from st3d_plugin.sim.close_range import simulated_sweep
        from st3d_plugin.sim.lidar import sensor_from_profile

        sensor = sensor_from_profile("kitti_hdl64e")
        sweeps = [simulated_sweep(sensor, "road", seed)[0] for seed in range(3)]
        sweeps = [np.c_[s[:, :3], np.zeros(len(s))].astype(np.float32) for s in sweeps]
        what = "3 simulated HDL-64E road sweeps, turned and shuffled"
    for i in range(FRAMES):
        pts = sweeps[i % len(sweeps)]
        rng = np.random.default_rng(i)
        pts = pts[rng.permutation(len(pts))]
        angle = 2 * np.pi * (i // len(sweeps)) / (FRAMES // len(sweeps))
        c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
        x, y = pts[:, 0].copy(), pts[:, 1].copy()
        pts[:, 0], pts[:, 1] = c * x - s * y, s * x + c * y
        pts.tofile(folder / f"{i:06d}.bin")
    return what


def command() -> list:
    script = Path(sys.executable).parent / "st3d-ld"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "st3d_plugin.cli.main"]


def run_command(arguments: list, env: dict) -> tuple:
    """Seconds of wall clock and of CPU (user + system, the command and its workers) of one
    ``st3d-ld`` command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(command() + arguments, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def run_folder(src: Path, out: Path, env: dict, workers: int) -> tuple:
    """``run_command`` of one ``beams downsample`` of the folder (a fresh output)."""
    shutil.rmtree(out, ignore_errors=True)
    return run_command(["beams", "downsample", str(src), "--mode", "16*", "--output", str(out),
                        "--workers", str(workers), "--quiet"], env)


START_UP = ["beams", "downsample", "--help"]  # the command's start-up: imports, no frame


def kmeans_s(files: list) -> tuple:
    """Mean seconds of wall clock and of CPU of K-Means (fit + predict, one thread) per sweep
    of ``files``."""
    wall, cpu = [], []
    with threadpool_limits(1):
        for path in files:
            pts = read_points(path, "kitti")
            start, start_cpu = time.perf_counter(), time.process_time()
            KMeansBeams(64).fit(pts).predict(pts)
            wall.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
    return statistics.mean(wall), statistics.mean(cpu)


def cold_ms(sweeps: list, repeats: int) -> list:
    """(median, min) ms of ``label_beams(points, 64)`` per sweep."""
    out = []
    for pts in sweeps:
        times = times_ms(lambda: label_beams(pts, 64), repeats)  # noqa: B023 (called at once)
        out.append((statistics.median(times), min(times)))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=15, help="cold fits per sweep and round")
    parser.add_argument("--kmeans-frames", type=int, default=3,
                        help="folder sweeps K-Means is timed on per round")
    parser.add_argument("--workers", type=int, default=1,
                        help="the command's --workers (1: one process, as K-Means' one thread)")
    parser.add_argument("--compare", default=None, metavar="TREE",
                        help="also time the command of another source tree (PYTHONPATH=TREE, "
                             "e.g. a `git archive` of an earlier commit) in every round")
    parser.add_argument("--no-pycache", action="store_true",
                        help="time the command compiling its modules (no bytecode cache)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_labeller_speed_") as tmp:
        src, out = Path(tmp) / "velodyne", Path(tmp) / "out"
        src.mkdir()
        what = make_folder(src)
        files = sorted(src.glob("*.bin"))
        sweeps = [read_points(p, "kitti") for p in files[:3]]  # the distinct sweeps, shuffled
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        if args.no_pycache:
            env["PYTHONDONTWRITEBYTECODE"] = "1"
        else:
            env.pop("PYTHONDONTWRITEBYTECODE", None)
            env["PYTHONPYCACHEPREFIX"] = str(Path(tmp) / "pycache")
        other = None if args.compare is None else {**env, "PYTHONPATH": args.compare,
                                                   "PYTHONPYCACHEPREFIX": str(Path(tmp) / "pyc2")}
        for e in [env] + ([other] if other else []):
            run_folder(src, out, e, args.workers)  # warm-up: the bytecode cache, the page cache
        folder, compared, kmeans, cold, start_up = [], [], [], [], []
        for _ in range(args.rounds):
            if other:
                compared.append(run_folder(src, out, other, args.workers))
            folder.append(run_folder(src, out, env, args.workers))
            start_up.append(run_command(START_UP, env))
            kmeans.append(kmeans_s(files[:args.kmeans_frames]))
            cold.append(cold_ms(sweeps, args.repeats))
        km_s = statistics.median(k[0] for k in kmeans)
        km_cpu = statistics.median(k[1] for k in kmeans)
        per_sweep = [statistics.median(c[i][0] for c in cold) for i in range(len(sweeps))]
        cold_med = statistics.median(per_sweep)
        folder_s = statistics.median(f[0] for f in folder)
        folder_cpu = statistics.median(f[1] for f in folder)
        start_s = statistics.median(f[0] for f in start_up)
        result = {
            "sweeps": what, "points": [len(p) for p in sweeps], "rounds": args.rounds,
            "workers": args.workers, "pycache": not args.no_pycache,
            "cold_fit_ms_median_per_sweep": [round(v, 1) for v in per_sweep],
            "cold_fit_ms_min_per_sweep": [round(min(c[i][1] for c in cold), 1)
                                          for i in range(len(sweeps))],
            "cold_fit_ms": round(cold_med, 1),
            "cold_fit_over_10ms_target": round(cold_med / COLD_TARGET_MS, 2),
            "kmeans_ms_per_sweep": round(1e3 * km_s, 1),
            "kmeans_over_cold_fit": round(1e3 * km_s / cold_med, 1),
            "folder_s_per_round": [round(f[0], 3) for f in folder],
            "folder_cpu_s_per_round": [round(f[1], 3) for f in folder],
            "kmeans_45_sweeps_s": round(FRAMES * km_s, 2),
            "kmeans_over_folder": round(FRAMES * km_s / folder_s, 1),
            "kmeans_over_folder_cpu": round(FRAMES * km_cpu / folder_cpu, 1),
            "folder_target_x": FOLDER_TARGET_X,
            # the floor: the same command's start-up with no frame to do (``--help``), what
            # the ratio would be if the fit and the 45 frames cost nothing, and what is left
            # a frame (fit included) within the target after the start-up
            "start_up_s_per_round": [round(f[0], 3) for f in start_up],
            "kmeans_over_start_up": round(FRAMES * km_s / start_s, 1),
            "ms_a_frame_left_at_target": round(
                1e3 * (FRAMES * km_s / FOLDER_TARGET_X - start_s) / FRAMES, 2),
            "ms_a_frame_now": round(1e3 * (folder_s - start_s) / FRAMES, 2)}
        if other:
            result.update({
                "compare": args.compare,
                "compare_folder_s_per_round": [round(f[0], 3) for f in compared],
                "compare_folder_cpu_s_per_round": [round(f[1], 3) for f in compared],
                "kmeans_over_compare_folder": round(
                    FRAMES * km_s / statistics.median(f[0] for f in compared), 1),
                "kmeans_over_compare_folder_cpu": round(
                    FRAMES * km_cpu / statistics.median(f[1] for f in compared), 1)})
        print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
