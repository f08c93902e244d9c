"""Box error statistics on hand-made matches."""
from __future__ import annotations

import numpy as np

from st3d_plugin.eval.box_errors import box_errors


def annos(rows, scores=None):
    """rows: (x, z, bottom y, l, h, w, rotation_y) per Car."""
    rows = np.asarray(rows, dtype=float).reshape(-1, 7)
    out = {"name": np.array(["Car"] * len(rows)), "location": rows[:, [0, 2, 1]],  # x, y, z
           "dimensions": rows[:, 3:6], "rotation_y": rows[:, 6]}
    if scores is not None:
        out["score"] = np.asarray(scores, dtype=float)
    return out


def test_errors_of_matched_boxes():
    gt = annos([[0, 10, 1.7, 4.0, 1.5, 1.6, 0.0], [5, 20, 1.7, 4.0, 1.5, 1.6, 1.0],
                [-5, 30, 1.7, 4.0, 1.5, 1.6, 0.5]])
    dt = annos([[0.3, 10.4, 1.8, 4.5, 1.5, 1.6, 0.1],        # 0.5 m off, 0.1 m low, 0.5 long
                [5, 20, 1.7, 4.0, 1.6, 1.5, 1.0 + np.pi],    # flipped
                [-5, 34, 1.7, 4.0, 1.5, 1.6, 0.5],           # 4 m away: unmatched
                [0, 10, 1.7, 4.0, 1.5, 1.6, 0.0]],           # a duplicate, scored too low
               scores=[0.9, 0.8, 0.9, 0.2])
    stats = box_errors([gt], [dt])
    assert (stats["ground_truths"], stats["matched"]) == (3, 2)
    assert np.isclose(stats["centre_m"]["median"], 0.25)
    assert stats["flipped"] == 0.5
    assert np.isclose(stats["heading_mod_pi_deg"]["p50"], np.degrees(0.05), atol=1e-6)
    assert np.isclose(stats["bottom_m"]["p10"], -0.09)  # the first is 0.1 m too low
    assert np.isclose(stats["length_m"]["p90"], 0.45)
    assert np.isclose(stats["width_m"]["p10"], -0.09)


def test_no_detections():
    stats = box_errors([annos([[0, 10, 1.7, 4, 1.5, 1.6, 0]])], [annos([], scores=[])])
    assert stats["matched"] == 0 and np.isnan(stats["centre_m"]["median"])
