"""KITTI-layout dataset (real KITTI and the simulator's output), numpy only.

Layout: ROOT/training/{velodyne,label_2,calib}/NNNNNN.*, optional ROOT/training/ring/NNNNNN.npy
(one uint8 laser index per velodyne point) and ROOT/ImageSets/{split}.txt. Samples follow
OpenPCDet's keys; see ``__getitem__``.

Randomness (augmentation, shuffling) comes from a generator seeded by (seed, epoch, index), so a
sample is the same whichever worker builds it; ``set_epoch`` and ``set_augmentation_intensity`` go
through shared memory, so they reach persistent loader workers too.

A sample is made in two steps: ``raw_frame`` (the raw scan, its ring labels, boxes and class ids,
with the ground-truth database's objects pasted in when gt_sampling is configured and training)
and ``sample_from_frame`` (camera crop, SHIFT_COOR, the other augmentation ops, encoding,
processor). The middle-domain wrapper takes the raw frame from the first step, so its pseudo
low-beam scans are thinned from the same composed scan, in the sensor's own frame (beam
geometry is about the sensor's origin), and shifted after.

A frame left with no points after the FOV and range filters is not an error: it becomes a sample
with zero points and zero voxels (and a logged warning), which ``collate_batch`` accepts.
"""
from __future__ import annotations

import logging
import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path
from typing import (TYPE_CHECKING, Any, Callable, Dict, List, Mapping, Optional, Sequence,
                    Tuple, Union)

import numpy as np

from st3d_plugin.beams.pointio import read_points
from st3d_plugin.config import REQUIRED, KeyTable, resolve_keys
from st3d_plugin.data.augmentation import AUGMENTOR_KEYS, AugmentationRecord, DataAugmentor
from st3d_plugin.data.config_checks import flag, is_list, is_number, numbers_list, text
from st3d_plugin.data.gt_sampling import GtSampler, parse_config
from st3d_plugin.data.kitti_files import frame_file, label_objects, read_ring, read_split
from st3d_plugin.data.processor import (ENCODING_KEYS, PROCESSOR_STEPS, DataProcessor,
                                        PointFeatureEncoder, take_points)
from st3d_plugin.errors import InputError
from st3d_plugin.formats.kitti import (Annotations, Calibration, boxes_lidar_to_camera,
                                       boxes_to_image, empty_annotations, fov_mask,
                                       observation_angle, read_calib, read_label, write_label)
from st3d_plugin.ops.box_np import limit_period

if TYPE_CHECKING:
    from st3d_plugin.eval.kitti import Results

PathLike = Union[str, os.PathLike]
# frame id -> (LiDAR boxes (M, 7), class ids (M,): 1..K, or -k for an ignore region of class k)
LabelSource = Callable[[str], Tuple[np.ndarray, np.ndarray]]
LOG = logging.getLogger(__name__)


def _is_point_cloud_range(value: Any) -> bool:
    return is_list(value) and len(value) == 6 and all(map(is_number, value)) \
        and all(value[axis] < value[axis + 3] for axis in range(3))


# the dataset config's keys, types and ranges; the augmentor's, the encoder's and the processor's
# blocks are their modules' tables (each step's keys are checked when the step is built)
DATASET_KEYS: KeyTable = {
    "DATASET": text("KittiDataset", choices=("KittiDataset",)),
    "DATA_PATH": (None, lambda v: v is None or (isinstance(v, (str, os.PathLike))
                                                 and bool(str(v))), "a folder path"),
    "POINT_CLOUD_RANGE": (REQUIRED, _is_point_cloud_range,
                          "[xmin, ymin, zmin, xmax, ymax, zmax]: six numbers, each max > its min"),
    "DATA_SPLIT": {"train": text("train"), "test": text("val")},
    "FOV_POINTS_ONLY": flag(True),
    # ST3D's: added to the points and boxes of every frame after the camera crop, taken off
    # predictions; puts sensors mounted at different heights in one frame (docs/training.md)
    "SHIFT_COOR": numbers_list(3, [0.0, 0.0, 0.0], note="[dx, dy, dz] in metres"),
    "IMAGE_SHAPE": numbers_list(2, (375, 1242), low=1, integral=True,  # KITTI's
                                note="(height, width) in pixels"),
    "DATA_AUGMENTOR": AUGMENTOR_KEYS,
    "POINT_FEATURE_ENCODING": ENCODING_KEYS,
    "DATA_PROCESSOR": PROCESSOR_STEPS,
}


@dataclass
class RawFrame:
    """A frame's scene before the camera crop and the augmentation ops: the raw scan (N, C)
    (the pasted database objects' points first when gt_sampling ran), its ring labels, LiDAR
    boxes (M, 7) and class ids (M,) as ``KittiDataset._objects`` gives them, and the record entry
    of the paste (None: nothing pasted)."""

    frame_id: str
    points: np.ndarray
    ring: Optional[np.ndarray]
    boxes: np.ndarray
    class_ids: np.ndarray
    calib: Calibration
    paste_entry: Optional[Dict[str, Any]] = None


class KittiDataset:
    """Frames of a KITTI-layout folder as OpenPCDet-style sample dicts."""

    def __init__(self, dataset_cfg: Mapping[str, Any], class_names: Sequence[str], training: bool,
                 root_path: Optional[PathLike] = None, split: Optional[str] = None,
                 seed: int = 0, where: str = "DATA_CONFIG"):
        """Every config value is checked here, before any file is read or loader worker starts;
        ``where`` is the config's dotted key in InputErrors, with its file when the caller knows
        it (``configs/st3d/base.yaml: DATA_CONFIG_TAR``)."""
        cfg = resolve_keys(dataset_cfg, DATASET_KEYS, where)
        self.cfg = dataset_cfg
        self.class_names = list(class_names)
        self.training = training
        self.seed = int(seed)
        self.point_cloud_range = np.asarray(cfg.POINT_CLOUD_RANGE, dtype=np.float64)
        self.image_shape = tuple(int(v) for v in cfg.IMAGE_SHAPE)
        self.fov_points_only = cfg.FOV_POINTS_ONLY
        self.shift_coor = np.asarray(cfg.SHIFT_COOR, dtype=np.float64)
        self.encoder = PointFeatureEncoder(cfg.POINT_FEATURE_ENCODING,
                                           f"{where}.POINT_FEATURE_ENCODING")
        # applied in training, but checked in both modes
        self.augmentor = DataAugmentor(cfg.DATA_AUGMENTOR, f"{where}.DATA_AUGMENTOR")
        sampling = [(op_where, parse_config(op_cfg, op_where))
                    for op_where, op_cfg in self.augmentor.scene_ops]
        self.processor = DataProcessor(cfg.DATA_PROCESSOR, self.point_cloud_range, training,
                                       f"{where}.DATA_PROCESSOR")
        self.voxel_size = self.processor.voxel_size
        self.grid_size = self.processor.grid_size
        self.num_point_features = self.encoder.num_point_features
        if root_path is None and cfg.DATA_PATH is None:
            raise InputError(f"{where}.DATA_PATH is missing and no root_path was given")
        self.root = Path(root_path if root_path is not None else cfg.DATA_PATH)
        self.split = split or cfg.DATA_SPLIT["train" if training else "test"]
        self.frame_ids = read_split(self.root, self.split)
        # gt_sampling's database is loaded for training only (OpenPCDet)
        self.gt_sampler: Optional[GtSampler] = None
        if training:
            for op_where, op_sampling in sampling:
                self.gt_sampler = GtSampler(op_sampling, self.root, self.class_names, op_where)
        # epoch, augmentation intensity; shared so that persistent workers see updates
        self._state = multiprocessing.RawArray("d", [0.0, 1.0])
        self._label_source: Optional[LabelSource] = None

    # ---- state a trainer changes between epochs ----
    def set_epoch(self, epoch: int) -> None:
        self._state[0] = float(epoch)

    def set_augmentation_intensity(self, intensity: float) -> None:
        """Scale the curriculum ops' ranges around their neutral value (ST3D's curriculum)."""
        if intensity < 0:
            raise InputError(f"intensity={intensity} should be >= 0")
        self._state[1] = float(intensity)

    def set_label_source(self, source: Optional[LabelSource]) -> None:
        """Take each frame's boxes from ``source(frame_id)`` instead of its label file (None: the
        label file again), e.g. pseudo labels on an unlabelled target, in the frame the model
        sees (SHIFT_COOR applied, as predictions are). Every box is then selected and movable;
        class ids < 0 stay ignore regions. Loader workers copy the source when they
        start, so a source that changes between epochs needs non-persistent workers."""
        self._label_source = source

    # ---- files ----
    def _file(self, folder: str, frame_id: str, suffix: str) -> Path:
        return frame_file(self.root, folder, frame_id, suffix)

    def get_lidar(self, frame_id: str) -> np.ndarray:
        return read_points(self._file("velodyne", frame_id, ".bin"))

    def get_ring(self, frame_id: str, num_points: int) -> Optional[np.ndarray]:
        return read_ring(self._file("ring", frame_id, ".npy"), num_points)

    def get_calib(self, frame_id: str) -> Calibration:
        return read_calib(self._file("calib", frame_id, ".txt"))

    def get_annotations(self, frame_id: str) -> Annotations:
        """The frame's camera-frame label (all objects, DontCare included), for the evaluator."""
        return read_label(self._file("label_2", frame_id, ".txt"))

    def __len__(self) -> int:
        return len(self.frame_ids)

    def sample_rng(self, index: int) -> np.random.Generator:
        """The sample's one generator, seeded by (seed, epoch, index): both steps draw from it."""
        return np.random.default_rng([self.seed, int(self._state[0]), index])

    def __getitem__(self, index: int) -> Dict[str, Any]:
        """points (N, C) float32, ring (N,) when the sidecar exists, voxels (V, P, C),
        voxel_coords (V, 3) [z, y, x], voxel_num_points (V,), gt_boxes (M, 8) float32 [box, class
        id 1..K], gt_names (M,), frame_id, aug_record, use_lead_xyz."""
        rng = self.sample_rng(index)
        return self.sample_from_frame(self.raw_frame(index, rng), rng)

    def raw_frame(self, index: int, rng: np.random.Generator) -> RawFrame:
        """The frame's raw scene; in training with gt_sampling, the database objects drawn from
        ``rng`` are pasted into the raw scan (before any crop or thinning)."""
        frame_id = self.frame_ids[index]
        points = self.get_lidar(frame_id)
        ring = self.get_ring(frame_id, len(points))
        calib = self.get_calib(frame_id)
        boxes, class_ids = self._objects(frame_id, calib)
        frame = RawFrame(frame_id, points, ring, boxes, class_ids, calib)
        if self.training and self.gt_sampler is not None:
            paste = self.gt_sampler(frame_id, points, ring, boxes, class_ids, rng)
            if paste is not None:
                frame = RawFrame(frame_id, paste.points, paste.ring, paste.boxes,
                                 paste.class_ids, calib, paste.entry)
        return frame

    def sample_from_frame(self, frame: RawFrame, rng: np.random.Generator) -> Dict[str, Any]:
        """Camera crop, SHIFT_COOR, the augmentation ops (training), features and the point
        processor; the frame itself is left as it is (the middle domain thins it afterwards)."""
        sample: Dict[str, Any] = {"points": frame.points, "frame_id": frame.frame_id,
                                  "use_lead_xyz": True}
        if frame.ring is not None:
            sample["ring"] = frame.ring
        if self.fov_points_only:
            take_points(sample, np.flatnonzero(fov_mask(frame.points, frame.calib,
                                                        self.image_shape)))
        boxes, class_ids = frame.boxes.copy(), frame.class_ids
        sample["points"] = self.shifted(sample["points"])
        boxes[:, :3] += self.shift_coor
        selected = class_ids != 0
        record = AugmentationRecord([] if frame.paste_entry is None else [frame.paste_entry])
        if self.training and self.augmentor.ops:
            state = self.augmentor(sample["points"], boxes, selected, rng, float(self._state[1]))
            take_points(sample, state.kept)
            sample["points"], boxes = state.points, state.boxes
            record.entries.extend(state.record.entries)
            boxes[:, 6] = limit_period(boxes[:, 6])
        class_ids = class_ids[selected]
        sample["gt_boxes"] = np.column_stack([boxes[selected], class_ids]).astype(np.float32) \
            .reshape(-1, 8)
        sample["gt_names"] = np.array(self.class_names)[np.abs(class_ids).astype(int) - 1]
        sample["aug_record"] = record
        sample["points"] = self.encoder(sample["points"]).astype(np.float32)
        self.processor(sample, rng)
        if len(sample["points"]) == 0:
            LOG.warning("frame %s of %s has no points after filtering; it gives an empty sample",
                        frame.frame_id, self.root)
        return sample

    def shifted(self, points: np.ndarray) -> np.ndarray:
        """``points`` (N, C) in the frame the model sees: SHIFT_COOR added to x, y, z (a new
        array; the same one when there is no shift)."""
        if not self.shift_coor.any():
            return points
        out = points.copy()
        out[:, :3] += self.shift_coor.astype(points.dtype)
        return out

    def _objects(self, frame_id: str, calib: Calibration) -> Tuple[np.ndarray, np.ndarray]:
        """LiDAR boxes (M, 7) and class ids (M,) of the frame before augmentation: 0 marks an
        object of a class not trained on (it takes part in augmentation, then is dropped)."""
        if self._label_source is not None:
            boxes, class_ids = self._label_source(frame_id)
            boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
            class_ids = np.asarray(class_ids, dtype=np.float32).reshape(-1)
            if len(class_ids) != len(boxes) or np.any(class_ids == 0) or \
                    np.any(np.abs(class_ids) > len(self.class_names)):
                raise InputError(f"label source for frame {frame_id}: {len(boxes)} boxes with "
                                 f"class ids {class_ids.tolist()}; ids should be +-1.."
                                 f"{len(self.class_names)}, one per box")
            boxes[:, :3] -= self.shift_coor  # to the sensor's frame, as a label file's boxes
            return boxes, class_ids
        annos = self.get_annotations(frame_id)
        rows, boxes = label_objects(annos, calib)
        names = annos["name"][rows]
        class_ids = np.array([self.class_names.index(n) + 1 if n in self.class_names else 0
                              for n in names], np.float32)
        return boxes, class_ids

    # ---- evaluation ----
    def predictions_to_annotations(self, pred_dict: Mapping[str, Any], frame_id: str
                                   ) -> Annotations:
        """LiDAR predictions (pred_boxes (K, 7), pred_scores (K,), pred_labels (K,) 1-based, numpy
        or CPU tensors; SHIFT_COOR is taken off) -> KITTI camera-frame annotations with 2-D
        boxes, alpha and score, and ``boxes_lidar`` in the sensor's frame."""
        boxes = np.asarray(pred_dict["pred_boxes"], dtype=np.float64).reshape(-1, 7) \
            - np.concatenate([self.shift_coor, np.zeros(4)])  # the sensor's frame
        scores = np.asarray(pred_dict["pred_scores"], dtype=np.float64).reshape(-1)
        labels = np.asarray(pred_dict["pred_labels"]).astype(np.int64).reshape(-1)
        if len(labels) and (labels.min() < 1 or labels.max() > len(self.class_names)):
            raise InputError(f"pred_labels should be in 1..{len(self.class_names)}, got "
                             f"{labels.min()}..{labels.max()}")
        annos = empty_annotations(with_score=True)
        annos["frame_id"] = frame_id
        annos["boxes_lidar"] = boxes
        if len(boxes) == 0:
            return annos
        calib = self.get_calib(frame_id)
        location, dimensions, rotation_y = boxes_lidar_to_camera(boxes, calib)
        annos.update(
            name=np.array(self.class_names)[labels - 1], truncated=np.zeros(len(boxes)),
            occluded=np.zeros(len(boxes)),
            alpha=observation_angle(boxes, rotation_y),
            bbox=boxes_to_image(boxes, calib, self.image_shape), dimensions=dimensions,
            location=location, rotation_y=rotation_y, score=scores)
        return annos

    def evaluation(self, det_annos: Sequence[Annotations],
                   class_names: Optional[Sequence[str]] = None) -> "Results":
        """KITTI AP of per-frame detections (from ``predictions_to_annotations``, each with its
        ``frame_id``) against this dataset's labels; see ``st3d_plugin.eval.kitti.evaluate``."""
        from st3d_plugin.eval.kitti import evaluate  # torch (rotated IoU): keep it out of workers

        gt_annos = [self.get_annotations(annos["frame_id"]) for annos in det_annos]
        return evaluate(gt_annos, det_annos, classes=list(class_names or self.class_names))

    def write_predictions(self, det_annos: Sequence[Annotations], folder: PathLike) -> List[Path]:
        """One KITTI detection file (label columns + score) per frame, for ``st3d-ld eval``."""
        paths = []
        for annos in det_annos:
            path = Path(folder) / f"{annos['frame_id']}.txt"
            write_label(path, annos)
            paths.append(path)
        return paths
