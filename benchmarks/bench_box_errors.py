"""Box errors of a detection folder against its labels: centre, heading (and the share flipped
by a half turn), bottom, length / width / height (st3d_plugin/eval/box_errors.py), for detections
matched to ground truths by BEV centre within --max-distance with a score of at least
--min-score. The detection folder is what `st3d-ld test` (or any tool) writes in KITTI format.

    python benchmarks/bench_box_errors.py --gt_dir data/sim/.../label_2 --det_dir OUT/eval/final_result/data
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from st3d_plugin.eval.box_errors import box_errors
from st3d_plugin.eval.files import read_label_dirs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gt_dir", required=True)
    parser.add_argument("--det_dir", required=True)
    parser.add_argument("--class_name", default="Car")
    parser.add_argument("--max-distance", type=float, default=1.0)
    parser.add_argument("--min-score", type=float, default=0.3)
    parser.add_argument("--json", action="store_true", help="only the JSON object")
    args = parser.parse_args()
    frames, gt_annos, dt_annos = read_label_dirs(args.gt_dir, args.det_dir)
    # only the frames the detection folder covers (a val split of a larger label folder)
    present = {path.stem for path in Path(args.det_dir).glob("*.txt")}
    pairs = [(g, d) for f, g, d in zip(frames, gt_annos, dt_annos) if f in present]
    stats = box_errors([g for g, _ in pairs], [d for _, d in pairs], args.class_name,
                       args.max_distance, args.min_score)
    if not args.json:
        print(f"{stats['matched']} of {stats['ground_truths']} {args.class_name} boxes matched "
              f"(centre within {args.max_distance} m, score >= {args.min_score})")
        print(f"centre error: median {stats['centre_m']['median']:.2f} m, p90 "
              f"{stats['centre_m']['p90']:.2f} m")
        print(f"heading error: median {stats['heading_deg']['median']:.1f} deg; flipped by about "
              f"180 deg: {100 * stats['flipped']:.1f} %; modulo 180: median "
              f"{stats['heading_mod_pi_deg']['p50']:.1f} deg")
        for key, name in (("bottom_m", "bottom (up +)"), ("length_m", "length"),
                          ("width_m", "width"), ("height_m", "height")):
            q = stats[key]
            print(f"{name}: median {q['p50']:+.2f} m, p10 {q['p10']:+.2f}, p90 {q['p90']:+.2f}")
    print(json.dumps(stats))


if __name__ == "__main__":
    main()
