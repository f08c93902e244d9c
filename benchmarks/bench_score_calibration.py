"""How far a detector's scores can be trusted as pseudo labels: per score bin, how many detections
and which share of them hit a ground-truth box (BEV IoU >= 0.5 and >= 0.7). ST3D's SCORE_THRESH /
NEG_THRESH assume a well-calibrated SECOND-IoU; a short-trained CPU model's scores top out far
lower, and a threshold above them leaves self-training with almost no positives.

Reads KITTI label files and KITTI-format detection files (what ``st3d-ld test`` and every
evaluation of ``st3d-ld run`` write under ``.../eval/final_result/data``), matched by name:

    python benchmarks/bench_score_calibration.py \\
        --gt_dir data/sim/kitti_like/small/source/training/label_2 \\
        --det_dir output/run/default/kitti_16s/seed_0/direct/eval/final_result/data

Labels of the *target* are read here, so use it to understand a model on data where you have
some labels (a labelled sample of the target, or the simulator), not inside self-training.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from st3d_plugin.eval.files import read_label_dirs
from st3d_plugin.selftrain.calibration import best_overlaps

EDGES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gt_dir", required=True)
    parser.add_argument("--det_dir", required=True)
    parser.add_argument("--class_name", default="Car")
    args = parser.parse_args()
    frame_ids, gt_annos, det_annos = read_label_dirs(args.gt_dir, args.det_dir)
    written = {path.stem for path in Path(args.det_dir).glob("*.txt")}
    pairs = [(g, d) for frame, g, d in zip(frame_ids, gt_annos, det_annos) if frame in written]
    gt_annos, det_annos = [g for g, _ in pairs], [d for _, d in pairs]  # the evaluated frames
    scores = np.concatenate([d["score"][d["name"] == args.class_name] for d in det_annos])
    overlaps = np.concatenate([best_overlaps(g, d, args.class_name)
                               for g, d in zip(gt_annos, det_annos)])
    objects = int(sum((g["name"] == args.class_name).sum() for g in gt_annos))
    bins = np.clip(np.digitize(scores, EDGES) - 1, 0, len(EDGES) - 2)
    rows = []
    print(f"{len(gt_annos)} frames, {objects} labelled {args.class_name} boxes, "
          f"{len(scores)} detections")
    print("score bin   detections  hit@0.5  hit@0.7  detections above the bin's low edge")
    for k in range(len(EDGES) - 1):
        inside = bins == k
        count = int(inside.sum())
        hit5 = float((overlaps[inside] >= 0.5).mean()) if count else 0.0
        hit7 = float((overlaps[inside] >= 0.7).mean()) if count else 0.0
        above = int((scores >= EDGES[k]).sum())
        rows.append({"low": EDGES[k], "high": EDGES[k + 1], "detections": count,
                     "hit_0.5": hit5, "hit_0.7": hit7, "at_or_above_low": above})
        print(f"{EDGES[k]:.1f} - {EDGES[k + 1]:.1f}  {count:10d}  {hit5:7.2f}  {hit7:7.2f}  "
              f"{above:10d}")
    print(json.dumps({"frames": len(gt_annos), "objects": objects, "bins": rows}))


if __name__ == "__main__":
    main()
