"""How good a self-training run's pseudo labels are, against labels the run never read: the
precision of the positive and the ignored boxes, what became of each labelled car (a positive,
only an ignored box, or nothing: then every anchor on it is trained as background), and how well
the positives that hit a car locate it (3-D IoU with that car, the share at KITTI's 0.7, heading
and size errors). ST3D assumes a detector that finds most cars; a weak one teaches its misses as
background, and a positive below 0.7 teaches a box that the metric scores as a miss.

Reads a pseudo-label bank (``.../ps_label/ps_label_e<N>.npz``, written by every self-training
step) and the KITTI label and calib folders of the frames it covers (for a pseudo target such
as 16*: the source root, whose labels the thinned scans share):

    python benchmarks/bench_pseudo_labels.py \\
        --bank output/run/default/kitti_16s/seed_0/ld_st3d/ps_label/ps_label_e0.npz \\
        --root data/sim/kitti_like/small/source

Labels of the *target* are read here: a diagnostic for the simulator or a labelled sample,
never an input to self-training.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from st3d_plugin.config import load_config
from st3d_plugin.eval.kitti import DIFFICULTIES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT
from st3d_plugin.formats.kitti import boxes_camera_to_lidar, read_calib, read_label
from st3d_plugin.ops.iou import boxes_bev_iou, paired_boxes_iou3d
from st3d_plugin.selftrain.pseudo_labels import PseudoLabelBank


MODERATE = DIFFICULTIES.index("moderate")


def car_boxes(root: Path, frame_id: str, class_name: str) -> tuple[np.ndarray, np.ndarray]:
    """(M, 7) LiDAR-frame boxes of ``class_name`` in the frame's label file, and (M,) whether
    KITTI's moderate level counts each (the boxes the table's AP scores)."""
    label = read_label(root / "training" / "label_2" / f"{frame_id}.txt")
    calib = read_calib(root / "training" / "calib" / f"{frame_id}.txt")
    keep = label["name"] == class_name
    height = label["bbox"][keep, 3] - label["bbox"][keep, 1]
    moderate = ((label["occluded"][keep] <= MAX_OCCLUSION[MODERATE])
                & (label["truncated"][keep] <= MAX_TRUNCATION[MODERATE])
                & (height > MIN_HEIGHT[MODERATE]))
    return boxes_camera_to_lidar(label["location"][keep], label["dimensions"][keep],
                                 label["rotation_y"][keep], calib), moderate


def _localisation(boxes: np.ndarray, cars: np.ndarray, bev: np.ndarray, hit_iou: float
                  ) -> np.ndarray:
    """Each positive that hits a car (its (P, M) BEV IoU ``bev`` with the cars reaching
    ``hit_iou``) against its best car (highest BEV IoU): (3-D IoU, heading error in [0, pi],
    length, width, height and centre-z errors)."""
    hit = (bev >= hit_iou).any(axis=1)
    boxes, best = boxes[hit], cars[bev[hit].argmax(axis=1)]
    iou3d = paired_boxes_iou3d(torch.from_numpy(boxes[:, :7]).double(),
                               torch.from_numpy(best).double()).numpy()
    turn = np.abs((boxes[:, 6] - best[:, 6] + np.pi) % (2 * np.pi) - np.pi)
    size = boxes[:, 3:6] - best[:, 3:6]
    return np.column_stack([iou3d, turn, size, boxes[:, 2] - best[:, 2]])


def _quality_summary(rows: np.ndarray) -> dict:
    if not len(rows):
        return {"positives": 0}
    def p10_p90(values: np.ndarray) -> list:
        return [float(np.percentile(values, 10)), float(np.percentile(values, 90))]

    return {"positives": len(rows), "iou3d_median": float(np.median(rows[:, 0])),
            "iou3d_at_0.7": float((rows[:, 0] >= 0.7).mean()),
            "flipped": float((rows[:, 1] > np.pi / 2).mean()),
            "length_m": p10_p90(rows[:, 2]), "width_m": p10_p90(rows[:, 3]),
            "height_m": p10_p90(rows[:, 4]), "z_median_m": float(np.median(rows[:, 5]))}


def _shift_coor(bank: Path) -> np.ndarray:
    """DATA_CONFIG_TAR.SHIFT_COOR of the self-training run that wrote ``bank``
    (RUN/ps_label/ps_label_eN.npz next to RUN/config.yaml), zeros without one."""
    config = bank.resolve().parent.parent / "config.yaml"
    shift = None
    if config.is_file():
        shift = (load_config(config).get("DATA_CONFIG_TAR") or {}).get("SHIFT_COOR")
    return np.zeros(3) if shift is None else np.asarray(shift, dtype=np.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bank", required=True, type=Path)
    parser.add_argument("--root", required=True, type=Path, help="KITTI root of the labels")
    parser.add_argument("--class_name", default="Car")
    parser.add_argument("--iou", type=float, default=0.5, help="BEV IoU of a hit")
    parser.add_argument("--shift-coor", type=float, nargs=3, default=None, metavar="D",
                        help="the run's DATA_CONFIG_TAR.SHIFT_COOR (pseudo boxes are in the "
                             "model's frame; default: the config.yaml of the bank's run "
                             "folder, else none)")
    args = parser.parse_args()
    bank = PseudoLabelBank.load(args.bank)
    shift = _shift_coor(args.bank) if args.shift_coor is None else np.array(args.shift_coor)
    if shift.any():
        moved = (0.0 - shift).tolist()  # 0.0 - 0.0 is 0.0 where -0.0 would print
        print(f"pseudo boxes moved by {moved} into the labels' frame (SHIFT_COOR)")
    totals = dict.fromkeys(("positive", "positive_hit", "ignored", "ignored_hit"), 0)
    fates = {group: dict.fromkeys(("cars", "positive", "ignored_only"), 0)
             for group in ("all", "moderate")}
    located = []  # per positive that hits a car: (3-D IoU, heading error, dl, dw, dh, dz)
    for frame_id in sorted(bank.frames):
        boxes = bank[frame_id].boxes.copy()
        boxes[:, :3] -= shift
        cars, moderate = car_boxes(args.root, frame_id, args.class_name)
        positive, ignored = boxes[:, 7] > 0, boxes[:, 7] < 0
        bev = np.zeros((len(boxes), len(cars)))
        if len(cars) and len(boxes):
            bev = boxes_bev_iou(torch.from_numpy(boxes[:, :7]).double(),
                                torch.from_numpy(cars).double()).numpy()
        hits = bev >= args.iou
        totals["positive"] += int(positive.sum())
        totals["ignored"] += int(ignored.sum())
        totals["positive_hit"] += int(hits[positive].any(axis=1).sum())
        totals["ignored_hit"] += int(hits[ignored].any(axis=1).sum())
        if hits[positive].any():
            located.append(_localisation(boxes[positive], cars, bev[positive], args.iou))
        as_positive = hits[positive].any(axis=0)
        only_ignored = hits[ignored].any(axis=0) & ~as_positive
        for group, mask in (("all", np.ones(len(cars), bool)), ("moderate", moderate)):
            fates[group]["cars"] += int(mask.sum())
            fates[group]["positive"] += int(as_positive[mask].sum())
            fates[group]["ignored_only"] += int(only_ignored[mask].sum())
    precision = {name: totals[f"{name}_hit"] / max(totals[name], 1)
                 for name in ("positive", "ignored")}
    print(f"{len(bank)} frames; {totals['positive']} positive and {totals['ignored']} ignored "
          f"pseudo boxes; precision (BEV IoU >= {args.iou}): positives "
          f"{precision['positive']:.2f}, ignored {precision['ignored']:.2f}")
    shares = {}
    for group, counts in fates.items():
        cars = max(counts["cars"], 1)
        shares[group] = {"positive": counts["positive"] / cars,
                         "only_ignored": counts["ignored_only"] / cars,
                         "background": 1 - (counts["positive"] + counts["ignored_only"]) / cars}
        print(f"{counts['cars']} labelled {args.class_name} boxes ({group}): "
              f"{shares[group]['positive']:.2f} a positive, "
              f"{shares[group]['only_ignored']:.2f} only ignored, "
              f"{shares[group]['background']:.2f} background (no pseudo box)")
    quality = _quality_summary(np.concatenate(located) if located else np.zeros((0, 6)))
    if quality["positives"]:
        print(f"{quality['positives']} positives on a car: 3-D IoU median "
              f"{quality['iou3d_median']:.3f}, {quality['iou3d_at_0.7']:.2f} at >= 0.7; "
              f"heading flipped (> 90 deg) {quality['flipped']:.2f}; length / width / height "
              "error p10 / p90 " + ", ".join(f"{quality[k][0]:+.2f} / {quality[k][1]:+.2f} m"
                                             for k in ("length_m", "width_m", "height_m"))
              + f"; centre z error median {quality['z_median_m']:+.3f} m")
    print(json.dumps({"totals": totals, "precision": precision, "cars": fates,
                      "shares": shares, "localisation": quality}))


if __name__ == "__main__":
    main()
