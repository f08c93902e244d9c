"""Pseudo-label bands read off the labelling model's precision on labelled source data."""
from __future__ import annotations

import json

import numpy as np
import torch

from st3d_plugin.cli.main import main
from st3d_plugin.config import load_config
from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.formats.kitti import boxes_camera_to_lidar
from st3d_plugin.selftrain import loop
from st3d_plugin.selftrain.calibration import calibrate_bands, lowest_score_with_precision
from st3d_plugin.selftrain.pseudo_labels import PseudoLabelBank
from test_selftrain_loop import CONFIGS, tiny_st3d_command, workdir  # noqa: F401 (fixture)


def test_lowest_score_with_precision():
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2])
    right = np.array([1, 1, 1, 0, 1, 0, 0, 0], dtype=bool)
    # precision of the detections scored >= s: 1, 1, 1, .75, .8, .67, .57, .5
    assert lowest_score_with_precision(scores, right, 0.8) == 0.5
    assert lowest_score_with_precision(scores, right, 1.0) == 0.7
    assert lowest_score_with_precision(scores, right, 0.5) == 0.2
    assert lowest_score_with_precision(scores[::-1].copy(), right[::-1].copy(), 0.8) == 0.5
    assert lowest_score_with_precision(scores, np.zeros(8, bool), 0.5) == 1.0
    assert lowest_score_with_precision(np.zeros(0), np.zeros(0, bool), 0.5) == 1.0


class LabelEcho(torch.nn.Module):
    """A 'detector' that finds each labelled car at score 0.9, and a wrong box there (a tenth of
    the car's footprint: BEV IoU 0.01) at 0.6 and another at 0.3: its bands are known."""

    def __init__(self, dataset: KittiDataset) -> None:
        super().__init__()
        self.dataset = dataset
        self.weight = torch.nn.Parameter(torch.zeros(1))

    def forward(self, batch):
        return batch

    def post_process(self, batch):
        out = []
        for frame_id in batch["frame_id"]:
            annos = self.dataset.get_annotations(frame_id)
            cars = annos["name"] == "Car"
            boxes = boxes_camera_to_lidar(annos["location"][cars], annos["dimensions"][cars],
                                          annos["rotation_y"][cars],
                                          self.dataset.get_calib(frame_id))
            small = boxes * np.array([1, 1, 1, 0.1, 0.1, 1, 1])
            all_boxes = np.concatenate([boxes, small, small])
            scores = np.repeat([0.9, 0.6, 0.3], len(boxes))
            out.append({"pred_boxes": torch.from_numpy(all_boxes).float(),
                        "pred_scores": torch.from_numpy(scores).float(),
                        "pred_labels": torch.ones(len(all_boxes), dtype=torch.long)})
        return out


def test_bands_from_the_models_precision_on_labelled_frames(tiny_sim_data):
    cfg = load_config(CONFIGS / "source_only.yaml")
    root = tiny_sim_data / "kitti_like" / "tiny" / "source"
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 2, training=False,
                                          workers=0, root_path=root)
    bands = calibrate_bands(LabelEcho(dataset), loader, dataset, ["Car"], 0.8, 0.4, 0.5,
                            torch.device("cpu"), progress=False)
    # above 0.9 all are right (precision 1); above 0.6, half (0.5 >= 0.4); above 0.3, a third
    assert bands["SCORE_THRESH"] == [np.float32(0.9)] and bands["NEG_THRESH"] == [np.float32(0.6)]
    car = bands["classes"]["Car"]
    assert car["positives"] == car["right_positives"] == car["objects"] > 0
    assert car["ignored"] == car["objects"] and car["right_ignored"] == 0


def test_self_training_takes_the_calibrated_bands(workdir, monkeypatch):
    """With CALIBRATE_BANDS the bands come from the source val split, are saved with the run
    (with what they were calibrated with: other settings calibrate again), and the pseudo labels
    follow them."""
    calls = []

    def fixed_bands(model, loader, dataset, class_names, *args, **kwargs):
        calls.append((dataset.split, args[:3]))
        return {"SCORE_THRESH": [0.05], "NEG_THRESH": [0.01], "classes": {}}

    monkeypatch.setattr(loop, "calibrate_bands", fixed_bands)
    monkeypatch.chdir(workdir)
    command = tiny_st3d_command(
        "bands", "SELF_TRAIN.SCORE_THRESH", "[0.9]", "SELF_TRAIN.NEG_THRESH", "[0.9]",
        "SELF_TRAIN.CALIBRATE_BANDS.ENABLED", "true", "SELF_TRAIN.OPTIMIZATION.NUM_EPOCHS", "1")
    assert main(command) == 0
    assert calls == [("val", (0.8, 0.4, 0.5))]  # the source's labelled val split
    st = workdir / "output" / "st3d" / "bands" / "self_train"
    stored = json.loads((st / "bands.json").read_text())
    assert stored["settings"]["POSITIVE_PRECISION"] == 0.8
    bank = PseudoLabelBank.load(st / "ps_label" / "ps_label_e0.npz")
    kept = np.concatenate([bank[f].boxes for f in bank.frames])
    assert len(kept) and (kept[:, 8] >= 0.01 - 1e-6).all()
    positive = kept[:, 7] > 0
    assert positive.any() and (kept[positive, 8] >= 0.05 - 1e-6).all()
    assert main(command) == 0 and len(calls) == 1  # a resumed run reuses them
    (st / "bands.json").write_text(json.dumps({**stored, "settings": {"other": 1}}))
    assert main(command) == 0 and len(calls) == 2  # stale: calibrated again


def test_tied_scores_count_together():
    scores = np.array([0.9, 0.9, 0.6, 0.6, 0.6, 0.6])
    right = np.array([1, 1, 1, 0, 0, 0], dtype=bool)
    # above 0.6 (all four at 0.6 included): 3 of 6 right; the first 0.6 alone would give 3 of 3
    assert lowest_score_with_precision(scores, right, 0.8) == np.float64(0.9)
    assert lowest_score_with_precision(scores, right, 0.5) == np.float64(0.6)
