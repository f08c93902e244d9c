"""The plugin inside the real ST3D (``../shared/st3d``, CVMI-Lab/ST3D 8100ff4), on the CPU.

A session fixture copies the checkout to a temporary folder and prepares it as ``st3d-ld smoke``
does (``patch --cpu --kitti-configs``, a tiny simulated KITTI set with ST3D's own infos, its 16*
copy). Each test then runs a short script with ST3D's own code in that copy (a subprocess with
``tools/`` as working directory and the copy importable as ``pcdet``, the way ST3D's tools run),
so the CPU runtime's patches never reach this test process. Skipped, saying why, when the folder
or ST3D's CPU requirements (``pip install -e '.[st3d-cpu]'``) are absent.
"""
from __future__ import annotations

import filecmp
import importlib.util
import json
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any, Dict

import numpy as np
import pytest
import torch

from st3d_plugin.cli.main import main as cli_main
from st3d_plugin.engine.checkpoint import load_checkpoint, load_model_state
from st3d_plugin.integrations.st3d_kitti_configs import remove_kitti_configs, write_kitti_configs
from st3d_plugin.integrations.st3d_patch import apply_patch, revert_patch
from st3d_plugin.integrations.st3d_smoke import (SmokeSettings, copy_checkout, environment,
                                                 prepare_checkout)

SHARED_ST3D = Path(__file__).resolve().parents[1].parent / "shared" / "st3d"
REQUIREMENTS = ("spconv", "numba", "skimage", "tensorboardX")


@pytest.fixture(scope="session")
def st3d_source() -> Path:
    if not (SHARED_ST3D / "tools" / "train.py").is_file():
        pytest.skip(f"ST3D is not available at {SHARED_ST3D}")
    missing = [name for name in REQUIREMENTS if importlib.util.find_spec(name) is None]
    if missing:
        pytest.skip(f"running ST3D on the CPU needs {missing}: pip install -e '.[st3d-cpu]'")
    return SHARED_ST3D


@pytest.fixture(scope="session")
def st3d_copy(st3d_source: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("st3d")
    return prepare_checkout(st3d_source, base, SmokeSettings(train_frames=4, val_frames=2))


def run_st3d(root: Path, script: str, timeout: int = 300) -> Dict[str, Any]:
    """Run ``script`` with ST3D's tools/ as working directory; the JSON its last line prints."""
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=root / "tools",
                            env=environment(root), capture_output=True, text=True,
                            timeout=timeout)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-6000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


DATASET = """
    import json, logging
    import numpy as np, torch
    from pcdet.config import cfg, cfg_from_yaml_file
    from pcdet.datasets import build_dataloader
    from pcdet.models import build_network, load_data_to_gpu

    def dataset(cfg_file, block="DATA_CONFIG", path=None, training=True):
        cfg_from_yaml_file(cfg_file, cfg)
        data_cfg = cfg[block]
        if path is not None:
            data_cfg.DATA_PATH = path
        names = data_cfg.get("CLASS_NAMES", cfg.CLASS_NAMES)
        return build_dataloader(data_cfg, names, 2, False, workers=0,
                                logger=logging.getLogger("t"), training=training)
"""


def test_paired_scans_collate_and_each_keeps_boxes_with_its_own_points(st3d_copy: Path) -> None:
    """ST3D's KittiDataset crops scans to the camera before prepare_data (the labeller then saw
    too few lasers) and passes num_points_in_gt through to collate_batch, which np.stacks it
    across frames of different box counts (TypeError)."""
    out = run_st3d(st3d_copy, DATASET + """
    from st3d_plugin.beams.plan import parse_mode
    from st3d_plugin.integrations.pcdet_adapter import PairedPcdetDataset
    from st3d_plugin.ops.box_np import points_in_boxes_np
    source, _, _ = dataset("cfgs/kitti-ld_models/pointpillar_car.yaml", path="../data/kitti")
    paired = PairedPcdetDataset(source, parse_mode("16*", 64), "default", seed=0)
    np.random.seed(0)
    samples = [paired[i] for i in range(len(paired))]
    batch = paired.collate_batch(samples)
    def empty_boxes(scan):
        boxes = scan["gt_boxes"]
        return int((points_in_boxes_np(scan["points"][:, :3], boxes[:, :7]).sum(1) == 0).sum())
    print(json.dumps({
        "raw_boxes": [int(len(source.kitti_infos[i]["annos"]["name"])) for i in range(len(source))],
        "student_boxes": [len(s["gt_boxes"]) for s in samples],
        "teacher_boxes": [len(s["teacher"]["gt_boxes"]) for s in samples],
        "student_points": [len(s["points"]) for s in samples],
        "teacher_points": [len(s["teacher"]["points"]) for s in samples],
        "empty": [empty_boxes(s) for s in samples] + [empty_boxes(s["teacher"]) for s in samples],
        "keys": sorted(batch), "teacher_keys": sorted(batch["teacher"]),
        "batch_size": int(batch["batch_size"]),
        "fov_points_only": bool(source.dataset_cfg.FOV_POINTS_ONLY)}))
    """)
    assert len(set(out["raw_boxes"])) > 1  # frames of different box counts in one batch
    assert out["batch_size"] == len(out["student_boxes"])
    assert "num_points_in_gt" not in out["keys"] and "num_points_in_gt" not in out["teacher_keys"]
    assert out["empty"] == [0] * len(out["empty"])  # every kept box is hit by its scan's points
    assert sum(out["student_boxes"]) <= sum(out["teacher_boxes"])
    assert all(s < t / 2 for s, t in zip(out["student_points"], out["teacher_points"]))
    assert out["fov_points_only"]  # the camera crop is restored after each frame


def test_a_checkpoint_of_st3ds_own_training_code_is_a_teacher(st3d_copy: Path,
                                                              tmp_path: Path) -> None:
    """ST3D's adam_onecycle checkpoints hold numpy float64s; a weights-only read refused them."""
    path = tmp_path / "checkpoint_epoch_1.pth"
    run_st3d(st3d_copy, DATASET + f"""
    from train_utils.optimization import build_optimizer, build_scheduler
    from train_utils.train_utils import checkpoint_state, save_checkpoint
    source, _, _ = dataset("cfgs/kitti-ld_models/pointpillar_car.yaml", path="../data/kitti")
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), source)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    scheduler, _ = build_scheduler(optimizer, total_iters_each_epoch=4, total_epochs=2,
                                   last_epoch=-1, optim_cfg=cfg.OPTIMIZATION)
    scheduler.step(1)
    save_checkpoint(checkpoint_state(model, optimizer, 1, 1), filename={str(path)[:-4]!r})
    print(json.dumps({{}}))
    """)
    with pytest.raises(pickle.UnpicklingError, match="numpy"):  # what a bare weights-only read says
        torch.load(path, weights_only=True)
    state = load_checkpoint(path)
    assert state["optimizer_state"] and state["epoch"] == 1
    weights = load_model_state(path)
    assert any(key.startswith("dense_head.") for key in weights)


def test_kitti_self_training_configs_run_the_model_on_their_target(st3d_copy: Path) -> None:
    """The target took kitti_dataset.yaml's range and 0.05 m voxels while PointPillars is built
    for 0.16 m pillars: PointPillarScatter raised IndexError. Each PointPillars and SECOND-IoU
    config runs its model, built on the source set as train.py builds it, on a target batch;
    PV-RCNN (pointnet2 ops, which a CPU lacks) is checked up to the grid."""
    out = run_st3d(st3d_copy, DATASET + """
    results = {}
    for detector in ("pointpillar", "secondiou", "pvrcnn"):
        for mode in ("32", "32s", "16", "16s"):
            name = f"cfgs/kitti-ld_models/{detector}_st3d_{mode}.yaml"
            source, _, _ = dataset(name, path="../data/kitti", training=False)
            target, loader, _ = dataset(name, "DATA_CONFIG_TAR", path="../data/kitti_16s",
                                        training=False)
            result = {"grids": [source.grid_size.tolist(), target.grid_size.tolist()],
                      "classes": list(cfg.CLASS_NAMES)}
            if detector == "pointpillar" or (detector == "secondiou" and mode == "16s"):
                model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), source).eval()
                batch = next(iter(loader))
                load_data_to_gpu(batch)
                with torch.no_grad():
                    result["frames"] = len(model(batch)[0])
            results[name] = result
    print(json.dumps(results))
    """)
    assert len(out) == 12
    for name, result in out.items():
        assert result["grids"][0] == result["grids"][1], name
        assert result["classes"] == ["Car"], name
    assert sum("frames" in r for r in out.values()) == 5
    assert all(r["frames"] == 2 for r in out.values() if "frames" in r)


def test_two_stage_teacher_hands_on_the_dense_heads_boxes(st3d_copy: Path) -> None:
    """In eval mode SECOND-IoU's ROI head replaces batch_box_preds with its ~100 refined,
    zero-padded boxes; the distillation's proposals must come from the dense head."""
    out = run_st3d(st3d_copy, DATASET + """
    from st3d_plugin.distill.roi_sampler import select_proposals
    from st3d_plugin.integrations.pcdet_adapter import PcdetDetectorAdapter, copy_detector
    source, loader, _ = dataset("cfgs/kitti-ld_models/secondiou_car.yaml", path="../data/kitti",
                                training=False)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), source)
    copied = copy_detector(model)
    teacher = PcdetDetectorAdapter(model).eval()
    with torch.no_grad():
        out = teacher(next(iter(loader)))
    proposals = select_proposals(out["batch_box_preds"], out["batch_cls_preds"], 9000, 512, 0.8)
    kept = proposals.boxes[proposals.valid]
    print(json.dumps({
        "boxes": list(out["batch_box_preds"].shape),
        "anchors": int(model.dense_head.anchors[0].numel() // 7),
        "post_nms": int(cfg.MODEL.ROI_HEAD.NMS_CONFIG.TEST.NMS_POST_MAXSIZE),
        "zero_proposals": int((kept[:, 3:6] == 0).all(dim=1).sum()),
        "predictions": len(out["pred_dicts"]),
        "shares_dataset": copied.dataset is model.dataset,
        "own_head": copied.dense_head is not model.dense_head}))
    """)
    assert out["boxes"][1] == out["anchors"] > out["post_nms"]
    assert out["zero_proposals"] == 0 and out["predictions"] == 2
    assert out["shares_dataset"] and out["own_head"]


def test_patched_train_py_offers_the_entry_points_methods(st3d_copy: Path) -> None:
    result = subprocess.run([sys.executable, "train.py", "--help"], cwd=st3d_copy / "tools",
                            env=environment(st3d_copy), capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "--pretrain {lidar_distill}" in result.stdout and "--pretrain_cfg" in result.stdout


def test_cpu_rotate_iou_matches_st3ds_kernel(st3d_copy: Path) -> None:
    """ST3D's numba.cuda kernel, run by numba's CUDA simulator, against the CPU version that
    takes its place in the KITTI evaluation, for every criterion."""
    rng = np.random.default_rng(0)
    boxes = np.concatenate([rng.uniform(-4, 4, (10, 2)), rng.uniform(0.5, 4, (10, 2)),
                            rng.uniform(-3.2, 3.2, (10, 1))], axis=1).astype(np.float32)
    query = boxes[rng.permutation(10)[:7]] + rng.normal(0, 0.4, (7, 5)).astype(np.float32)
    query[:, 2:4] = np.abs(query[:, 2:4]) + 0.3
    kernel = st3d_copy / "pcdet" / "datasets" / "kitti" / "kitti_object_eval_python" / \
        "rotate_iou.py"
    script = f"""
    import importlib.util, json, numpy as np
    spec = importlib.util.spec_from_file_location("st3d_rotate_iou", {str(kernel)!r})
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    boxes, query = np.array({boxes.tolist()}, np.float32), np.array({query.tolist()}, np.float32)
    print(json.dumps({{str(c): module.rotate_iou_gpu_eval(boxes, query, c).tolist()
                      for c in (-1, 0, 1, 2)}}))
    """
    env = {**environment(st3d_copy), "NUMBA_ENABLE_CUDASIM": "1"}
    env.pop("NUMBA_DISABLE_JIT", None)
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    expected = json.loads(result.stdout.strip().splitlines()[-1])
    from st3d_plugin.integrations.pcdet_cpu.kitti_rotate_iou import rotate_iou_gpu_eval
    for criterion, values in expected.items():
        ours = rotate_iou_gpu_eval(boxes, query, int(criterion))
        assert np.allclose(ours, np.array(values), atol=2e-4), criterion
    assert np.asarray(expected["-1"]).max() > 0.2  # the cases overlap


def test_patch_and_configs_revert_to_the_identical_checkout(st3d_source: Path,
                                                            tmp_path: Path) -> None:
    copy = copy_checkout(st3d_source, tmp_path / "st3d")
    pristine = copy_checkout(st3d_source, tmp_path / "pristine")
    apply_patch(copy, cpu=True)
    write_kitti_configs(copy)
    assert (copy / "pcdet" / "version.py").is_file()
    remove_kitti_configs(copy)
    revert_patch(copy)

    def differences(compare: filecmp.dircmp) -> list:
        found = compare.left_only + compare.right_only + compare.diff_files + compare.funny_files
        return found + [d for sub in compare.subdirs.values() for d in differences(sub)]

    compare = filecmp.dircmp(copy, pristine, ignore=["__pycache__"])
    assert differences(compare) == []
    for path in pristine.rglob("*.py"):  # byte for byte, not only by size and time
        assert path.read_bytes() == (copy / path.relative_to(pristine)).read_bytes()


@pytest.mark.timeout(900)
@pytest.mark.parametrize("detector", ["pointpillar", "second_iou"])
def test_smoke_runs_st3ds_own_tools_end_to_end(st3d_source: Path, detector: str,
                                               tmp_path: Path,
                                               capsys: pytest.CaptureFixture) -> None:
    """`st3d-ld smoke`: train.py source-only, train.py --pretrain lidar_distill (two stages,
    mimic loss logged) with ST3D self-training (two pseudo-label rounds, one memory-ensemble
    update), test.py with ST3D's KITTI evaluation."""
    assert cli_main(["smoke", str(st3d_source), "--detector", detector, "--json", "--quiet",
                     "--workdir", str(tmp_path)]) == 0
    report = json.loads(capsys.readouterr().out)
    stages = report["lidar_distill"]["stages"]
    assert [s["stage"] for s in stages] == ["32", "16*"]
    assert all(np.isfinite(s["loss_mimic"]) and s["loss_mimic"] > 0 for s in stages)
    assert report["self_training"]["pseudo_label_epochs"] == [0, 1]
    assert report["self_training"]["memory_ensemble_updates"] >= 1
    for block in ("source", "eval"):
        assert 0.0 <= report[block]["AP_BEV"] <= 100.0 and 0.0 <= report[block]["AP_3D"] <= 100.0
    assert report["seconds"] > 0 and report["workdir"] is None
    assert not any(tmp_path.iterdir())  # the copy is gone
    assert not os.path.exists(report["lidar_distill"]["final"])
