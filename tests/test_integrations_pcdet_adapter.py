"""The pcdet adapter against stand-ins that have pcdet's interfaces (CI has no pcdet).

FakePcdetDataset has DatasetTemplate's shape: ``__getitem__`` builds the raw dict and calls
``self.prepare_data(data_dict=...)``, which filters boxes without points, augments with
``np.random``'s global state, shuffles, voxelises and redraws a frame that lost every box;
``collate_batch`` is a staticmethod giving numpy arrays. FakePcdetDetector wraps our reference
PointPillars the way pcdet's one-stage detectors behave: modules fill the batch dict in place,
training returns ``(ret_dict, tb_dict, disp_dict)`` and keeps the predictions in the dense
head's ``forward_ret_dict``, eval returns ``(pred_dicts, recall_dict)``.
"""
from __future__ import annotations

import copy
import logging
import sys
import types
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Dict, List

import numpy as np
import pytest
import torch
import yaml
from torch import nn

from models_synthetic import TINY_RANGE, TINY_VOXEL, car_points, one_torch_thread, tiny_config  # noqa: F401 (fixture)
from st3d_plugin.beams.plan import parse_mode
from st3d_plugin.data.processor import points_to_voxels
from st3d_plugin.distill.mimic import MimicHook
from st3d_plugin.engine.checkpoint import load_model_state
from st3d_plugin.errors import InputError
from st3d_plugin.integrations import pcdet_entry
from st3d_plugin.integrations.pcdet_adapter import (BeamLabelSource, PairedPcdetDataset,
                                                    PcdetDetectorAdapter)
from st3d_plugin.models.build import build_detector
from st3d_plugin.ops.box_np import points_in_boxes_np

BEAMS = 64
RING = 3  # the ring column of the fake scans (x, y, z, ring)
FAST = {"NMS_PRE_MAXSIZE": 200, "NMS_POST_MAXSIZE": 32, "ROI_PER_IMAGE": 16, "GRID_SIZE": 3}
GRID = np.round((TINY_RANGE[3:] - TINY_RANGE[:3]) / TINY_VOXEL).astype(np.int64)


def beam_rings(points: np.ndarray) -> np.ndarray:
    """64 lasers from -24 to +2 degrees, from the sensor at the origin."""
    elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    return np.clip(np.round((elevation + 24.0) / 26.0 * (BEAMS - 1)), 0, BEAMS - 1)


class FakePcdetDataset(torch.utils.data.Dataset):
    """pcdet's DatasetTemplate contract on synthetic frames; frame ``empty`` has only a box that
    no point hits (pcdet drops it and draws another frame)."""

    def __init__(self, frames: int = 4, empty: int = -1) -> None:
        self.training = True
        self.class_names = ["Car"]
        self.point_cloud_range = TINY_RANGE.astype(np.float32)
        self.voxel_size = TINY_VOXEL.astype(np.float32)
        self.grid_size = GRID
        self.num_point_features = 4
        self.frames = frames
        self.empty = empty

    def __len__(self) -> int:
        return self.frames

    def __getitem__(self, index: int) -> Dict[str, Any]:
        rng = np.random.default_rng(index)
        box = np.array([10.0 + index, 2.0 - index, -0.9, 3.9, 1.6, 1.56, 0.3 * index])
        far = np.array([24.0, 12.0, 5.0, 1.0, 1.0, 1.0, 0.0])
        ground = np.column_stack([rng.uniform(2, 25, 3000), rng.uniform(-12, 12, 3000),
                                  np.full(3000, -1.7)])
        cloud = np.concatenate([ground, car_points(box, rng)])
        points = np.column_stack([cloud, beam_rings(cloud)]).astype(np.float32)
        gt = far[None] if index == self.empty else box[None]
        return self.prepare_data(data_dict={"points": points, "frame_id": f"{index:06d}",
                                            "gt_boxes": gt.astype(np.float32),
                                            "gt_names": np.array(["Car"] * len(gt))})

    def prepare_data(self, data_dict: Dict[str, Any]) -> Dict[str, Any]:
        points, gt = data_dict["points"].copy(), data_dict["gt_boxes"].copy()
        counts = data_dict.get("num_points_in_gt")
        if counts is None:
            counts = points_in_boxes_np(points[:, :3], gt[:, :7]).sum(axis=1)
        gt = gt[counts >= 1]
        if len(gt) == 0:  # pcdet draws another frame
            return self.__getitem__(np.random.randint(self.__len__()))
        if np.random.choice([False, True]):
            points[:, 1], gt[:, 1], gt[:, 6] = -points[:, 1], -gt[:, 1], -gt[:, 6]
        angle = np.random.uniform(-np.pi / 8, np.pi / 8)
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, -s], [s, c]], np.float32)
        points[:, :2] = points[:, :2] @ rot.T
        gt[:, :2] = gt[:, :2] @ rot.T
        gt[:, 6] += angle
        scale = np.random.uniform(0.95, 1.05)
        points[:, :3] *= scale
        gt[:, :6] *= scale
        points = points[np.random.permutation(len(points))]
        voxels, coords, num = points_to_voxels(points, self.voxel_size, self.point_cloud_range,
                                               32, 16000)
        return {"points": points, "frame_id": data_dict["frame_id"], "voxels": voxels,
                "voxel_coords": coords, "voxel_num_points": num,
                "gt_boxes": np.column_stack([gt, np.ones(len(gt))]).astype(np.float32),
                "use_lead_xyz": True}

    @staticmethod
    def collate_batch(batch_list: List[Dict[str, Any]]) -> Dict[str, Any]:
        out: Dict[str, Any] = {}
        for key in batch_list[0]:
            values = [sample[key] for sample in batch_list]
            if key in ("voxels", "voxel_num_points"):
                out[key] = np.concatenate(values)
            elif key in ("points", "voxel_coords"):
                out[key] = np.concatenate([np.pad(v, ((0, 0), (1, 0)), constant_values=i)
                                           for i, v in enumerate(values)])
            elif key == "gt_boxes":
                boxes = np.zeros((len(values), max(len(v) for v in values), 8), np.float32)
                for i, v in enumerate(values):
                    boxes[i, :len(v)] = v
                out[key] = boxes
            else:
                out[key] = np.stack(values)
        out["batch_size"] = len(batch_list)
        return out


class FakeDenseHead:
    """pcdet's dense head keeps training-mode predictions in forward_ret_dict."""

    def __init__(self) -> None:
        self.forward_ret_dict: Dict[str, Any] = {}

    def generate_predicted_boxes(self, batch_size: int, cls_preds: torch.Tensor,
                                 box_preds: torch.Tensor, dir_cls_preds: Any):
        ret = self.forward_ret_dict
        if not (cls_preds is ret["cls_preds"] and box_preds is ret["box_preds"]
                and dir_cls_preds is ret["dir_cls_preds"]):
            raise AssertionError("generate_predicted_boxes got other tensors than the head's")
        return ret["decoded"]


class FakePcdetDetector(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        dataset = SimpleNamespace(class_names=["Car"], grid_size=GRID,
                                  point_cloud_range=TINY_RANGE, voxel_size=TINY_VOXEL,
                                  num_point_features=4)
        self.net = build_detector(tiny_config().MODEL, 1, dataset)
        self.dense_head = FakeDenseHead()

    def forward(self, batch_dict: Dict[str, Any]):
        batch_dict.update(self.net(batch_dict))
        for key in ("point_cloud_range", "voxel_size", "spatial_features_2d_stride"):
            batch_dict.pop(key, None)  # pcdet records no map geometry
        if not self.training:
            return self.net.post_process(batch_dict), {}
        terms = self.net.losses(batch_dict)
        anchors = torch.arange(self.net.dense_head.anchors.shape[0])
        self.dense_head.forward_ret_dict = {
            "cls_preds": batch_dict["cls_preds"], "box_preds": batch_dict["box_preds"],
            "dir_cls_preds": batch_dict["dir_cls_preds"],
            "decoded": (batch_dict.pop("batch_cls_preds"),
                        self.net.dense_head.decode(batch_dict, anchors))}
        loss = torch.stack(list(terms.values())).sum()
        return {"loss": loss}, {k: float(v.detach()) for k, v in terms.items()}, {}

    def post_processing(self, batch_dict: Dict[str, Any]):
        return self.net.post_process(batch_dict), {}

    def load_params_from_file(self, filename: str, logger: Any, to_cpu: bool = False) -> None:
        self.load_state_dict(torch.load(filename, map_location="cpu",
                                        weights_only=True)["model_state"])


@pytest.fixture(autouse=True)
def seeded(one_torch_thread):
    torch.manual_seed(0)
    np.random.seed(0)


def rows(points: np.ndarray) -> set:
    return {row.tobytes() for row in np.ascontiguousarray(points)}


def paired(frames: int = 4, empty: int = -1, mode: str = "32") -> PairedPcdetDataset:
    return PairedPcdetDataset(FakePcdetDataset(frames, empty), parse_mode(mode, BEAMS),
                              f"ring:{RING}")


def test_pair_shares_the_augmentation_and_keeps_every_other_beam():
    dataset = paired()
    sample = dataset[1]
    teacher = sample["teacher"]
    assert rows(sample["points"]) < rows(teacher["points"])  # same draws: a strict subset
    np.testing.assert_array_equal(sample["gt_boxes"], teacher["gt_boxes"])
    teacher_rings = set(np.unique(teacher["points"][:, RING]).astype(int))
    assert len(teacher_rings) > 20
    assert set(np.unique(sample["points"][:, RING]).astype(int)) == \
        {r for r in teacher_rings if r % 2 == 1}  # 64 -> 32 keeps rings 1, 3, ..., 63
    assert "prepare_data" not in vars(dataset.dataset)  # the interception is undone
    np.random.seed(5)
    first = dataset[1]["teacher"]
    np.random.seed(5)
    np.random.seed(np.random.randint(0, 2 ** 31 - 1))  # the one draw the wrapper takes
    plain = dataset.dataset[1]
    np.testing.assert_array_equal(first["points"], plain["points"])  # pcdet's own sample
    assert not np.array_equal(dataset[1]["teacher"]["points"][:, :3], first["points"][:, :3])


def test_a_redrawn_frame_stays_paired():
    dataset = paired(frames=3, empty=0)
    sample = dataset[0]  # frame 0 loses its far box: pcdet draws another frame for both scans
    assert sample["frame_id"] == sample["teacher"]["frame_id"] != "000000"
    assert rows(sample["points"]) < rows(sample["teacher"]["points"])


def test_collate_adds_the_collated_teacher():
    dataset = paired()
    batch = dataset.collate_batch([dataset[0], dataset[2]])
    teacher = batch["teacher"]
    assert batch["batch_size"] == teacher["batch_size"] == 2
    assert set(np.unique(teacher["points"][:, 0])) == {0, 1}
    assert len(batch["points"]) < len(teacher["points"])
    np.testing.assert_array_equal(batch["gt_boxes"], teacher["gt_boxes"])
    assert list(batch["frame_id"]) == ["000000", "000002"]


def test_beam_label_sources():
    points = np.array([[1, 0, 0, 0], [2, 0, 0, 63]], np.float32)
    np.testing.assert_array_equal(BeamLabelSource.parse("ring:3").labels(points, 64), [0, 63])
    np.testing.assert_array_equal(BeamLabelSource.parse("row:3").labels(points, 64), [63, 0])
    with pytest.raises(InputError, match="points have 4 columns"):
        BeamLabelSource.parse("ring:4").labels(points, 64, source="p")
    for bad in ("column:3", "ring:x", "nope"):
        with pytest.raises(InputError, match="BEAM_LABELS"):
            BeamLabelSource.parse(bad)
    # the data's ring channel: pcdet samples have none beside their columns (ring:K)
    with pytest.raises(InputError, match="LIDAR_DISTILL.BEAM_LABELS='ring' .*'ring:K'"):
        PairedPcdetDataset(FakePcdetDataset(1), parse_mode("32", BEAMS), "ring")


def test_mimic_through_the_adapter_trains_the_student_only():
    dataset = paired()
    batch = dataset.collate_batch([dataset[0], dataset[1]])
    student = PcdetDetectorAdapter(FakePcdetDetector())
    teacher = PcdetDetectorAdapter(copy.deepcopy(student.detector))
    with torch.no_grad():
        for param in teacher.parameters():
            param.add_(0.05 * torch.randn_like(param))
    hook = MimicHook(teacher, FAST, point_cloud_range=list(TINY_RANGE),
                     voxel_size=list(TINY_VOXEL))
    hook.prepare(torch.device("cpu"))
    student.train()
    out = student(batch)
    anchors = out["batch_box_preds"].shape[1]
    assert out["spatial_features_2d"].shape[:2] == (2, 64)
    assert out["batch_box_preds"].shape == (2, anchors, 7)
    assert out["batch_cls_preds"].shape == (2, anchors, 1)
    assert isinstance(out["gt_boxes"], torch.Tensor) and "teacher" in out
    losses = {**student.losses(out), **hook.losses(out)}
    assert set(losses) == {"loss_det", "loss_mimic"}
    assert all(torch.isfinite(v) and v > 0 for v in losses.values())
    torch.stack(list(losses.values())).sum().backward()
    grads = [p.grad for p in student.parameters()]
    assert all(g is not None for g in grads) and any(bool(g.abs().sum() > 0) for g in grads)
    assert all(p.grad is None and not p.requires_grad for p in teacher.parameters())
    assert set(student.state_dict()) == set(student.detector.state_dict())  # pcdet's keys
    student.eval()
    with torch.no_grad():
        evaluated = student(dataset.collate_batch([dataset[3]]))
    preds = student.post_process(evaluated)
    assert len(preds) == 1 and set(preds[0]) >= {"pred_boxes", "pred_scores", "pred_labels"}


def test_losses_need_a_training_forward():
    with pytest.raises(InputError, match="pcdet_loss"):
        PcdetDetectorAdapter(FakePcdetDetector()).losses({})


def test_entry_point_refuses_without_pcdet(monkeypatch):
    monkeypatch.setitem(sys.modules, "pcdet", None)  # import pcdet raises ImportError
    args = SimpleNamespace(pretrain="lidar_distill", cfg_file="cfgs/x.yaml", pretrain_cfg=None)
    with pytest.raises(InputError, match="pcdet is not importable"):
        pcdet_entry.pretrain(args=args, cfg={}, model=None, source_set=None, logger=None,
                             output_dir="out")
    monkeypatch.setitem(sys.modules, "pcdet", types.ModuleType("pcdet"))
    with pytest.raises(InputError, match="runs 'lidar_distill' only"):
        pcdet_entry.pretrain(args=SimpleNamespace(pretrain="sn"), cfg={}, model=None,
                             source_set=None, logger=None, output_dir="out")


def test_the_config_is_found_from_cfg_file():
    path, cfg = pcdet_entry.find_pretrain_config(
        "lidar_distill", "./cfgs/da-waymo-nus_models/pointpillar/pointpillar.yaml", None)
    assert path.name == "pointpillar_ld.yaml" and cfg.LIDAR_DISTILL.TARGET_PROFILE
    path, _ = pcdet_entry.find_pretrain_config(
        "lidar_distill", "/x/ST3D/tools/cfgs/da-waymo-nus_models/pvrcnn_st3d/pvrcnn_st3d.yaml",
        None)
    assert path.name == "pvrcnn_ld_st3d.yaml"
    with pytest.raises(InputError, match="4 configs .*give --pretrain_cfg"):
        pcdet_entry.find_pretrain_config("lidar_distill", "cfgs/kitti-ld_models/pointpillar_car.yaml",
                                         None)
    kitti = str(pcdet_entry.PCDET_CONFIGS / "kitti" / "pointpillar_ld_16s.yaml")
    with pytest.raises(InputError, match="should be the --cfg_file"):
        pcdet_entry.find_pretrain_config("lidar_distill", "cfgs/other.yaml", kitti)
    for path in sorted(pcdet_entry.PCDET_CONFIGS.rglob("*_ld*.yaml")):
        pcdet_entry.resolve_pcdet_ld(pcdet_entry.load_config(path).LIDAR_DISTILL)


def write_ld_config(path: Path) -> Path:
    path.write_text(yaml.safe_dump({
        "PRETRAIN_METHOD": "lidar_distill", "ST3D_BASE": "cfgs/fake/fake.yaml",
        "LIDAR_DISTILL": {"SOURCE_PROFILE": "kitti_hdl64e", "STAGES": ["32"],
                          "STAGE_EPOCHS": [1, 1], "BEAM_LABELS": f"ring:{RING}",
                          "DISTILL": FAST}}))
    return path


def test_entry_point_runs_the_stages_and_hands_over_a_pcdet_checkpoint(tmp_path):
    model = FakePcdetDetector()
    before = copy.deepcopy(model.state_dict())
    args = SimpleNamespace(pretrain="lidar_distill", cfg_file="cfgs/fake/fake.yaml",
                           pretrain_cfg=str(write_ld_config(tmp_path / "ld.yaml")),
                           pretrained_model=None, batch_size=2, workers=0, launcher="none")
    cfg = {"OPTIMIZATION": {"OPTIMIZER": "adam", "LR": 0.003, "WEIGHT_DECAY": 0.0,
                            "NUM_EPOCHS": 5, "BATCH_SIZE_PER_GPU": 2, "DECAY_STEP_LIST": [9],
                            "LR_DECAY": 0.1, "LR_CLIP": 1e-7, "GRAD_NORM_CLIP": 10},
           "SELF_TRAIN": {}}
    run = dict(args=args, model=model, source_set=FakePcdetDataset(),
               logger=logging.getLogger("st3d"), output_dir=tmp_path / "out")
    final = pcdet_entry.run_lidar_distill(cfg=cfg, **run)
    run_dir = tmp_path / "out" / "lidar_distill"
    assert final == str(run_dir / "final.pth")
    student_ckpt = run_dir / "stage_1_32" / "ckpt" / "checkpoint_epoch_1.pth"
    assert (run_dir / "stage_0_source" / "ckpt" / "checkpoint_epoch_1.pth").is_file()
    plain = FakePcdetDetector()
    plain.load_params_from_file(final, logger=None, to_cpu=True)  # what ST3D's next line does
    for key, value in load_model_state(student_ckpt).items():
        torch.testing.assert_close(plain.state_dict()[key], value)
    assert any(not torch.equal(before[k], v) for k, v in plain.state_dict().items())
    for key, value in model.state_dict().items():  # ST3D's own model is never trained in place
        torch.testing.assert_close(value, before[key])
    # done stages are kept; without SELF_TRAIN pretraining is the whole job
    assert pcdet_entry.run_lidar_distill(cfg={k: v for k, v in cfg.items() if k != "SELF_TRAIN"},
                                         **run) is None
