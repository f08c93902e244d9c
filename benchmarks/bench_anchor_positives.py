"""Positive anchors per ground-truth box under the target assigner, for a detector config and
the anchor IoU thresholds given: how many anchors a car trains its box regression on.

    python benchmarks/bench_anchor_positives.py --thresholds 0.6,0.45 0.5,0.35

Runs on the training split of --data with the config's augmentation, a fixed seed, --batches
batches of 4 frames. Prints one line per threshold pair and the JSON last.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from st3d_plugin.config import load_config
from st3d_plugin.data.collate import collate_batch
from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.models.build import build_detector

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(REPO / "configs" / "st3d" / "source_only.yaml"))
    parser.add_argument("--data", default=str(REPO / "data" / "sim" / "kitti_like" / "small" /
                                               "source"))
    parser.add_argument("--thresholds", nargs="+", default=["0.6,0.45", "0.5,0.35"],
                        metavar="MATCHED,UNMATCHED")
    parser.add_argument("--batches", type=int, default=10)
    args = parser.parse_args()
    cfg = load_config(Path(args.config))
    cfg.DATA_CONFIG.DATA_PATH = args.data
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 4, training=True,
                                     workers=0)
    report = {}
    for pair in args.thresholds:
        matched, unmatched = (float(v) for v in pair.split(","))
        for anchor in cfg.MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG:
            anchor["matched_threshold"], anchor["unmatched_threshold"] = matched, unmatched
        torch.manual_seed(0)
        np.random.seed(0)
        model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
        positives = boxes = 0
        for b in range(args.batches):
            batch = collate_batch([dataset[(4 * b + j) % len(dataset)] for j in range(4)])
            gt_boxes = torch.as_tensor(batch["gt_boxes"])
            labels = model.dense_head.target_assigner.assign(gt_boxes)["box_cls_labels"]
            positives += int((labels > 0).sum())
            boxes += int((gt_boxes[..., 3] > 0).sum())  # padded rows are zeros
        report[pair] = positives / max(boxes, 1)
        print(f"matched {matched} / unmatched {unmatched}: {report[pair]:.1f} positive anchors "
              f"per ground-truth box ({boxes} boxes)")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
