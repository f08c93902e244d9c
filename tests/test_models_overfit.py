"""The first sanity check of any detector: it overfits a few frames.

A few simulated frames, no augmentation, the main job's detector config trained and tested by
the normal ``st3d-ld train`` / ``st3d-ld test`` paths, evaluated on the frames it trained on:
AP_3D (Car, R40, moderate, IoU 0.7) must reach 90. Before BatchNorm statistics were re-estimated
after the last epoch, such a run reached loss 0.002 and scored AP 0 in eval mode.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from st3d_plugin.cli.main import main
from st3d_plugin.sim.dataset import generate

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "models" / "pointpillar.yaml"
# KITTI's R40 AP samples recall at 40 points from the true positives' scores, so with N < 40
# counted ground truths it cannot exceed N / 40 even for perfect boxes: 8 frames hold >= 40
# moderate cars.
FRAMES = 8
EPOCHS = 30


@pytest.mark.timeout(600)
def test_detector_overfits_a_few_frames(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "data"
    generate(root, "kitti_hdl64e", {"train": list(range(FRAMES))}, seed=3, crop="sector",
             progress=False)
    monkeypatch.chdir(tmp_path)
    common = ["--cfg_file", str(CONFIG), "--set", "DATA_CONFIG.DATA_PATH", str(root),
              "DATA_CONFIG.DATA_SPLIT.test", "train",  # evaluate on the training frames
              "DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST", "[]",
              "OPTIMIZATION.NUM_EPOCHS", str(EPOCHS), "OPTIMIZATION.BATCH_SIZE_PER_GPU", "2"]
    assert main(["train", *common, "--extra_tag", "overfit", "--workers", "0"]) == 0
    checkpoint = tmp_path / "output" / "pointpillar" / "overfit" / "ckpt" / \
        f"checkpoint_epoch_{EPOCHS}.pth"
    assert main(["test", *common, "--ckpt", str(checkpoint), "--extra_tag", "overfit"]) == 0
    (result,) = (tmp_path / "output").rglob("result.json")
    car = json.loads(result.read_text())["Car"]
    assert car["3d"]["R40"]["moderate"] >= 90.0, car
