"""LiDAR Distillation on pcdet (ST3D / OpenPCDet) datasets and detectors, with our own pieces.

Three parts, none of which imports pcdet (only its objects' documented interfaces are used, so
CI checks them against stand-ins; :mod:`st3d_plugin.integrations.pcdet_entry` imports pcdet):

- :class:`PairedPcdetDataset` wraps a pcdet dataset so that every sample also carries the stage's
  pseudo low-beam scan. pcdet's ``__getitem__`` loads the frame and hands its raw dict to
  ``self.prepare_data``; the wrapper intercepts that call, thins the raw scan with
  :func:`st3d_plugin.beams.downsample.select_points` (beam labels from a ring / range-image-row
  column where the data keeps one, else from our labeller), and runs pcdet's own
  ``prepare_data`` on both scans with ``np.random`` reseeded to the same value before each.
- :class:`PcdetDetectorAdapter` makes a pcdet detector follow our batch-dict contract
  (``forward(batch) -> batch`` with ``spatial_features_2d``, ``batch_box_preds``,
  ``batch_cls_preds``; ``losses(batch)``; ``post_process(batch)``), so the engine's Trainer and
  the MimicHook drive it unchanged.
- :func:`export_pcdet_checkpoint` and :func:`copy_detector`: our checkpoints as pcdet reads
  them, and ST3D's model copied without its dataset. The stages that train with these pieces
  are :mod:`st3d_plugin.integrations.pcdet_stages`.

Why reseeding and not a replayed record (as :mod:`st3d_plugin.data.paired` does for our data):
pcdet's augmentor is a black box of the user's checkout that draws from ``np.random``'s global
state. Reseeding gives both scans its exact draws without knowing its code, provided no draw
depends on the number of points. That holds for world flip / rotation / scaling, object noise,
scaling and rotation (one draw per box) and ground-truth sampling (it draws from its database and
checks box collisions, never points). The one point-dependent step before the augmentor, pcdet's
filter of boxes without points, is made identical by giving both scans the full scan's
``num_points_in_gt`` (taken out again before collation, where pcdet would stack it). After
``prepare_data`` each scan then drops the boxes that none of its own points hit (fewer than the
dataset's ``MIN_POINTS_OF_GT``), as the official code filters each scan by its own points: a
student is never asked to find a car its thinned scan does not see. Sampled database objects are
pasted with their full-beam points into both scans (the KITTI configs turn gt_sampling off for
that reason).

Two-stage pcdet detectors (SECOND-IoU, PV-RCNN) replace ``batch_box_preds`` in eval mode with
their ROI head's refined boxes (TEST NMS, zero-padded); the adapter hands on the dense head's
boxes instead, captured as the ROI head is entered, so the distillation's proposals (TRAIN-like
NMS, 9000 -> 512 at 0.8) are drawn from the same candidates in both modes.
"""
from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from st3d_plugin.beams.downsample import frame_seed, select_points
from st3d_plugin.beams.label_source import DEFAULT_BEAM_LABELS, RING_OR_DEFAULT, BeamLabelSource
from st3d_plugin.beams.plan import Stage
from st3d_plugin.engine.checkpoint import load_checkpoint, load_model_state, save_checkpoint
from st3d_plugin.errors import InputError
from st3d_plugin.ops.box_np import points_in_boxes_np

LOGGER = logging.getLogger(__name__)
# batch entries pcdet's load_data_to_gpu leaves on the host
HOST_KEYS = ("frame_id", "metadata", "calib", "image_shape")
PER_BOX_KEYS = ("gt_boxes", "gt_scores")  # what prepare_data returns one row per box of
DENSE_KEYS = ("batch_box_preds", "batch_cls_preds", "cls_preds_normalized")
BEAM_LABELS_KEY = "LIDAR_DISTILL.BEAM_LABELS"


def pcdet_beam_labels(text: Any) -> BeamLabelSource:
    """``LIDAR_DISTILL.BEAM_LABELS`` for pcdet data, which carries no ring channel beside the
    columns of its points: ``ring`` alone (the channel, strict) is refused before any training."""
    source = BeamLabelSource.parse(text, BEAM_LABELS_KEY)
    if source.strict_ring:
        raise InputError(f"{BEAM_LABELS_KEY}={text!r} reads the data's ring channel, and pcdet "
                         "samples carry none beside the columns of their points: use 'ring:K' "
                         f"(the ring in column K), or {RING_OR_DEFAULT!r} / 'default' (the "
                         "default labeller)")
    return source


class PairedPcdetDataset(Dataset):
    """A pcdet dataset whose samples are the stage's pseudo scan, with the teacher's scan of the
    same frame, under the same augmentation, under ``teacher``.

    ``teacher_stage`` None: the teacher sees the full scan (else that denser pseudo scan). The
    thinning is seeded by the frame (:func:`frame_seed`), so a frame's pseudo scan is the same in
    every epoch and worker; the augmentation is drawn anew each time, as pcdet's.

    Beams are labelled and thinned on the whole scan: pcdet's KITTI dataset crops a scan to the
    camera's view (``FOV_POINTS_ONLY``) before ``prepare_data``, and the camera sees only some of
    the lasers (about 49 of 64 at close range), which leaves no sensor geometry to label by. So
    the crop is held off while the frame is read and applied, with the dataset's own
    ``get_fov_flag``, to both scans after thinning.
    """

    def __init__(self, dataset: Any, stage: Stage, beam_label_source: str = DEFAULT_BEAM_LABELS, *,
                 teacher_stage: Optional[Stage] = None, seed: int = 0) -> None:
        if teacher_stage is not None and teacher_stage.beams < stage.beams:
            raise InputError(f"teacher stage {teacher_stage.name} has fewer beams than the "
                             f"student's {stage.name}: the teacher should see the denser scan")
        self.dataset = dataset
        self.stage = stage
        self.teacher_stage = teacher_stage
        self.beam_source = pcdet_beam_labels(beam_label_source)
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        base = self.dataset
        base.prepare_data = self._prepare_pair  # shadows the class's method for this call only
        crop = self._camera_crop()
        if crop:
            base.dataset_cfg.FOV_POINTS_ONLY = False  # the scan reaches _prepare_pair whole
        try:
            return base[index]
        finally:
            del base.prepare_data
            if crop:
                base.dataset_cfg.FOV_POINTS_ONLY = True

    def _camera_crop(self) -> bool:
        """The dataset crops scans to the camera image (pcdet's KittiDataset)."""
        config = getattr(self.dataset, "dataset_cfg", None)
        return bool(config is not None and config.get("FOV_POINTS_ONLY", False)
                    and hasattr(self.dataset, "get_fov_flag"))

    def _in_camera_view(self, points: np.ndarray, data_dict: Mapping[str, Any]) -> np.ndarray:
        """The dataset's own FOV crop of ``points`` (undoing SHIFT_COOR, which it applies after)."""
        xyz = points[:, :3]
        shift = self.dataset.dataset_cfg.get("SHIFT_COOR", None)
        if shift is not None:
            xyz = xyz - np.asarray(shift, dtype=xyz.dtype)
        calib = data_dict["calib"]
        return points[self.dataset.get_fov_flag(calib.lidar_to_rect(xyz),
                                                data_dict["image_shape"], calib)]

    def _thin(self, points: np.ndarray, labels: np.ndarray, stage: Stage, frame_id: str
              ) -> np.ndarray:
        return points[select_points(points, labels, stage, seed=frame_seed(frame_id, self.seed),
                                    source=f"frame {frame_id}")]

    def _prepare_pair(self, data_dict: Dict[str, Any]) -> Dict[str, Any]:
        """pcdet's prepare_data on the teacher's and the student's scan, same random draws."""
        base = self.dataset
        frame_id = str(data_dict["frame_id"])
        points = data_dict["points"]
        labels = self.beam_source.labels(points, self.stage.source_beams,
                                         seed=frame_seed(frame_id, self.seed),
                                         source=f"frame {frame_id}")
        teacher_in, student_in = dict(data_dict), dict(data_dict)
        student_in["points"] = self._thin(points, labels, self.stage, frame_id)
        if self.teacher_stage is not None:
            teacher_in["points"] = self._thin(points, labels, self.teacher_stage, frame_id)
        if self._camera_crop():
            points = self._in_camera_view(points, data_dict)
            for scan in (teacher_in, student_in):
                scan["points"] = self._in_camera_view(scan["points"], data_dict)
        injected = base.training and "gt_boxes" in data_dict and \
            "num_points_in_gt" not in data_dict
        if injected:
            counts = points_in_boxes_np(points[:, :3], data_dict["gt_boxes"][:, :7]).sum(axis=1)
            teacher_in["num_points_in_gt"] = student_in["num_points_in_gt"] = counts
        prepare = type(base).prepare_data
        draw = int(np.random.randint(0, 2 ** 31 - 1))
        np.random.seed(draw)
        teacher = prepare(base, data_dict=teacher_in)
        if "teacher" in teacher:  # no box survived: pcdet drew another frame, already paired
            return teacher
        np.random.seed(draw)
        student = prepare(base, data_dict=student_in)
        if "teacher" in student:
            return student
        for scan in (teacher, student):
            if injected:
                scan.pop("num_points_in_gt", None)
            if base.training:
                self._keep_boxes_with_points(scan)
        if base.training and len(student["gt_boxes"]) == 0:
            # as pcdet does for a frame without boxes: another frame, paired the same way
            return base[int(np.random.randint(len(base)))]
        student["teacher"] = teacher
        return student

    def _keep_boxes_with_points(self, scan: Dict[str, Any]) -> None:
        """Drop the boxes that fewer than MIN_POINTS_OF_GT of the scan's own points hit."""
        boxes = scan.get("gt_boxes")
        if boxes is None or len(boxes) == 0:
            return
        minimum = int(getattr(self.dataset, "dataset_cfg", {}).get("MIN_POINTS_OF_GT", 1))
        counts = points_in_boxes_np(scan["points"][:, :3], boxes[:, :7]).sum(axis=1)
        keep = counts >= minimum
        for key in PER_BOX_KEYS:
            if key in scan:
                scan[key] = scan[key][keep]

    def collate_batch(self, samples: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
        """pcdet's ``collate_batch`` of the student samples, plus the collated teachers."""
        collate = self.dataset.collate_batch
        students = [{k: v for k, v in s.items() if k != "teacher"} for s in samples]
        batch = collate(students)
        batch["teacher"] = collate([s["teacher"] for s in samples])
        return batch


def to_model_device(batch: Mapping[str, Any], device: torch.device) -> Dict[str, Any]:
    """pcdet's load_data_to_gpu rule on a copy: numpy arrays (except :data:`HOST_KEYS`) become
    float tensors on ``device``; tensors move there; everything else stays."""
    out: Dict[str, Any] = {}
    for key, value in batch.items():
        if isinstance(value, np.ndarray) and key not in HOST_KEYS:
            value = torch.from_numpy(value).float().to(device)
        elif isinstance(value, torch.Tensor):
            value = value.to(device)
        out[key] = value
    return out


class PcdetDetectorAdapter(nn.Module):
    """A pcdet detector behind our contract; its state dict is the detector's own, so every
    checkpoint the engine writes loads with pcdet's ``load_params_from_file``.

    pcdet computes its loss inside ``forward`` in training mode and returns
    ``(ret_dict, tb_dict, disp_dict)``; in eval mode it post-processes and returns
    ``(pred_dicts, recall_dict)``. Both results go into the batch (``pcdet_loss``,
    ``pcdet_tb_dict``, ``pred_dicts``), not into the adapter, so it keeps no state between calls.
    """

    def __init__(self, detector: nn.Module) -> None:
        super().__init__()
        self.detector = detector

    def state_dict(self, destination: Any = None, prefix: str = "", keep_vars: bool = False
                   ) -> Dict[str, Any]:
        return self.detector.state_dict(destination=destination, prefix=prefix,
                                        keep_vars=keep_vars)

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True,
                        assign: bool = False) -> Any:
        # ``assign`` exists from torch 2.1 on: passed only when asked for
        extra = {"assign": True} if assign else {}
        return self.detector.load_state_dict(state_dict, strict=strict, **extra)

    def _device(self) -> torch.device:
        return next(self.detector.parameters()).device

    def forward(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        batch = to_model_device(batch, self._device())
        teacher = batch.pop("teacher", None)  # never the detector's input
        dense: Dict[str, Any] = {}
        roi_head = getattr(self.detector, "roi_head", None)
        hook = None if roi_head is None else roi_head.register_forward_pre_hook(
            lambda module, inputs: dense.update(
                {key: inputs[0][key] for key in DENSE_KEYS if key in inputs[0]}))
        try:
            out = self.detector(batch)  # pcdet's modules fill ``batch`` in place
        finally:
            if hook is not None:
                hook.remove()
        if self.detector.training:
            ret_dict, tb_dict, _ = out
            batch["pcdet_loss"], batch["pcdet_tb_dict"] = ret_dict["loss"], tb_dict
        else:
            batch["pred_dicts"] = out[0]
        batch.update(dense)  # the dense head's boxes, not the ROI head's refinements
        if "batch_box_preds" not in batch:
            self._add_dense_predictions(batch)
        if teacher is not None:
            batch["teacher"] = teacher
        return batch

    def _add_dense_predictions(self, batch: Dict[str, Any]) -> None:
        """One-stage pcdet heads keep training-mode predictions in ``forward_ret_dict``: decode
        them with the head's own ``generate_predicted_boxes`` (no gradient: only proposals)."""
        head = self.detector.dense_head
        ret = head.forward_ret_dict
        with torch.no_grad():
            cls_preds, box_preds = head.generate_predicted_boxes(
                batch_size=batch["batch_size"], cls_preds=ret["cls_preds"],
                box_preds=ret["box_preds"], dir_cls_preds=ret.get("dir_cls_preds"))
        batch["batch_cls_preds"], batch["batch_box_preds"] = cls_preds, box_preds
        batch["cls_preds_normalized"] = False

    def losses(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """pcdet's total training loss as ``loss_det`` (its tb_dict terms are floats, logged by
        pcdet, not differentiable)."""
        if "pcdet_loss" not in batch:
            raise InputError("the batch has no pcdet_loss: losses() needs a batch forwarded by "
                             "the adapter in training mode")
        return {"loss_det": batch["pcdet_loss"]}

    def post_process(self, batch: Dict[str, Any]) -> List[Dict[str, torch.Tensor]]:
        """Per-frame pred_boxes / pred_scores / pred_labels from pcdet's own post-processing."""
        if "pred_dicts" in batch:
            return batch["pred_dicts"]
        return self.detector.post_processing(batch)[0]


def export_pcdet_checkpoint(ckpt: Path, path: Path) -> Path:
    """The weights of a training checkpoint ``ckpt`` alone, in pcdet's checkpoint format, which
    ST3D's ``--pretrained_model`` and ``test.py --ckpt`` read (``load_params_from_file``)."""
    state = load_checkpoint(ckpt)
    save_checkpoint(path, {"model_state": load_model_state(ckpt), "epoch": int(state.get("epoch", 0)),
                           "it": int(state.get("it", 0)), "version": "st3d_plugin"})
    return path


def copy_detector(detector: nn.Module) -> nn.Module:
    """A deep copy of a pcdet detector that shares its ``dataset`` (pcdet detectors keep the
    whole source set as an attribute; copying it per teacher and student would triple it)."""
    dataset = getattr(detector, "dataset", None)
    memo = {} if dataset is None else {id(dataset): dataset}
    return copy.deepcopy(detector, memo)
