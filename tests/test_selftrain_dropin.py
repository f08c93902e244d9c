"""examples/ld_dropin_example.py (LD added to plain pseudo-label fine-tuning) runs on the tiny
preset and hands the distilled student to the method."""
from __future__ import annotations

import importlib.util
from pathlib import Path

from conftest import link_sim_data
from st3d_plugin.engine.checkpoint import load_checkpoint

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "ld_dropin_example.py"


def test_the_drop_in_example_runs_on_the_tiny_preset(tmp_path, monkeypatch, tiny_sim_data):
    monkeypatch.chdir(link_sim_data(tmp_path, tiny_sim_data))
    spec = importlib.util.spec_from_file_location("ld_dropin_example", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    results = example.main([
        "--output", "out", "--epochs", "1", "--threshold", "0.05", "--set",
        "DATA_CONFIG.DATA_PATH", "data/sim/kitti_like/tiny/source",
        "DATA_CONFIG.POINT_CLOUD_RANGE", "[0, -20.48, -3, 40.96, 20.48, 1]",
        "MODEL.POST_PROCESSING.SCORE_THRESH", "0.0",
        "MODEL.POST_PROCESSING.NMS_CONFIG.NMS_PRE_MAXSIZE", "64",
        "MODEL.POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE", "8",
        "LIDAR_DISTILL.DISTILL.NMS_PRE_MAXSIZE", "256", "LIDAR_DISTILL.DISTILL.ROI_PER_IMAGE", "16"])
    assert set(results) == {"Car"}
    student = load_checkpoint(tmp_path / "out" / "student" / "ckpt" / "checkpoint_epoch_1.pth")
    assert list(student["hooks"]) == ["0:MimicHook", "1:PreciseBNHook"]  # distilled, BN re-estimated
    assert (tmp_path / "out" / "adapted" / "ckpt" / "checkpoint_epoch_1.pth").is_file()
    assert (tmp_path / "out" / "eval" / "result.json").is_file()
