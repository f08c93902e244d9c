"""The middle domain of LiDAR Distillation: every frame as the teacher's scan and the stage's
pseudo low-beam scan, both under the one augmentation the frame drew.

The wrapped dataset builds the frame's raw scene (``raw_frame``: the raw scan, with the
ground-truth database's objects pasted in when gt_sampling is on) and its usual sample from it; its
augmentation record is then replayed on the pseudo scan (the rows the beam toolkit keeps of that
same composed raw scan, or the frame's file in an offline folder written by
``st3d-ld beams downsample``). So a pasted object keeps, in the pseudo scan, exactly its points that
the thinning keeps, on its own lasers (its ring labels come with it from the database; without
ring labels the labeller labels the composed scan). Replay is point-wise, so the
pseudo scan's points are, bit for bit, the full scan's corresponding points after augmentation.
Each scan is range-masked, shuffled and voxelised on its own by the wrapped dataset's processor.

The student sample keeps the standard keys; the teacher's sample sits under ``teacher``. The
teacher reads the full scan, or a denser pseudo scan (``teacher_stage``: stage j-1 of a
progressive chain). Beam labels come from ``beam_labels``, a ``BEAM_LABELS`` value
(:mod:`st3d_plugin.beams.label_source`; by default the ring sidecar where the frame has one, else
the default labeller, fitted once on the split's first frame and checked per frame, see
``SensorLabeller``). The stride pick is
seeded by ``frame_seed(frame_id, seed)``, so a frame's pseudo scan is the same in every epoch,
worker and run. The dataset modules stay numpy only; torch is imported in the collation only.
"""
from __future__ import annotations

import json
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

from st3d_plugin.beams.downsample import frame_seed, select_points
from st3d_plugin.beams.label_source import DEFAULT_BEAM_LABELS, BeamLabelSource
from st3d_plugin.beams.plan import Stage
from st3d_plugin.beams.pointio import read_points
from st3d_plugin.data.augmentation import AugmentationRecord
from st3d_plugin.data.kitti_dataset import KittiDataset, PathLike, RawFrame, fov_mask
from st3d_plugin.data.processor import take_points
from st3d_plugin.errors import InputError

if TYPE_CHECKING:
    from torch.utils.data import DataLoader

BEAMS_MANIFEST = "beams_manifest.json"  # written by ``st3d-ld beams downsample``
TEACHER_KEYS = ("points", "voxels", "voxel_coords", "voxel_num_points", "gt_boxes", "batch_size")
MANIFEST_STAGE_KEYS = ("source_beams", "mode", "beam_stride", "point_stride")


def check_offline_folder(folder: PathLike, stage: Stage) -> Path:
    """An offline pseudo-scan folder whose beams manifest describes ``stage``."""
    folder = Path(folder)
    path = folder / BEAMS_MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"{path}: cannot read the beams manifest ({exc.strerror}); an offline "
                         "folder is made by 'st3d-ld beams downsample'") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: unreadable beams manifest ({exc})") from exc
    wanted = {"source_beams": stage.source_beams, "mode": stage.name,
              "beam_stride": stage.beam_stride, "point_stride": stage.point_stride}
    differ = [f"{key}={manifest.get(key)!r} (stage {stage.name} needs {wanted[key]!r})"
              for key in MANIFEST_STAGE_KEYS if manifest.get(key) != wanted[key]]
    if differ:
        raise InputError(f"{path}: the folder holds another downsampling: {', '.join(differ)}")
    return folder


class MiddleDomainDataset:
    """Paired (teacher scan, stage scan) samples of a KITTI-layout dataset.

    ``stage`` is the student's pseudo scan; ``teacher_stage`` the teacher's (None: the full scan).
    ``offline_dirs`` maps stage names (``16*``) to folders of pre-downsampled scans used instead
    of online downsampling. With ``with_teacher=False`` samples carry the stage scan only
    (evaluation on a pseudo low-beam split, density alignment without distillation).
    ``beam_labels``: a ``BEAM_LABELS`` value, or one parsed with the name of its key.
    """

    def __init__(self, base: KittiDataset, stage: Stage, *, teacher_stage: Optional[Stage] = None,
                 beam_labels: Union[str, BeamLabelSource] = DEFAULT_BEAM_LABELS,
                 offline_dirs: Optional[Mapping[str, PathLike]] = None,
                 with_teacher: bool = True, seed: int = 0) -> None:
        if teacher_stage is not None:
            if teacher_stage.source_beams != stage.source_beams:
                raise InputError(f"teacher stage {teacher_stage.name} is for source_beams="
                                 f"{teacher_stage.source_beams}, student stage {stage.name} for "
                                 f"source_beams={stage.source_beams}")
            if teacher_stage.beams < stage.beams:
                raise InputError(f"teacher stage {teacher_stage.name} has fewer beams than the "
                                 f"student's {stage.name}: the teacher should see the denser scan")
        self.beam_labels = beam_labels if isinstance(beam_labels, BeamLabelSource) else \
            BeamLabelSource.parse(beam_labels)
        self.base = base
        self.stage = stage
        self.teacher_stage = teacher_stage
        self.with_teacher = with_teacher
        self.seed = int(seed)
        # the default labeller is fitted once, on the split's first frame, and checked per frame
        first = min(base.frame_ids) if len(base) else None
        self.labeller = self.beam_labels.labeller(
            stage.source_beams, reference=None if first is None else partial(base.get_lidar, first),
            reference_name=f"frame {first}", seed=self.seed)
        used = {stage.name: stage}
        if teacher_stage is not None:
            used[teacher_stage.name] = teacher_stage
        self.offline_dirs: Dict[str, Path] = {}
        for name, folder in (offline_dirs or {}).items():
            if name in used:
                self.offline_dirs[name] = check_offline_folder(folder, used[name])
        if self.offline_dirs and base.gt_sampler is not None:
            raise InputError(f"offline pseudo scans {sorted(self.offline_dirs)} were thinned from "
                             f"the files, without the objects gt_sampling pastes into each frame: "
                             f"downsample online (no OFFLINE_DIRS) or disable gt_sampling")

    # ---- what the loop, the builder and the evaluator read from a dataset ----
    def __len__(self) -> int:
        return len(self.base)

    @property
    def class_names(self) -> List[str]:
        return self.base.class_names

    @property
    def point_cloud_range(self) -> np.ndarray:
        return self.base.point_cloud_range

    @property
    def voxel_size(self) -> np.ndarray:
        return self.base.voxel_size

    @property
    def grid_size(self) -> np.ndarray:
        return self.base.grid_size

    @property
    def num_point_features(self) -> int:
        return self.base.num_point_features

    def set_epoch(self, epoch: int) -> None:
        self.base.set_epoch(epoch)

    def set_augmentation_intensity(self, intensity: float) -> None:
        self.base.set_augmentation_intensity(intensity)

    def predictions_to_annotations(self, pred_dict: Mapping[str, Any], frame_id: str) -> Any:
        return self.base.predictions_to_annotations(pred_dict, frame_id)

    def evaluation(self, det_annos: Sequence[Any], class_names: Optional[Sequence[str]] = None
                   ) -> Any:
        return self.base.evaluation(det_annos, class_names)

    def write_predictions(self, det_annos: Sequence[Any], folder: PathLike) -> List[Path]:
        return self.base.write_predictions(det_annos, folder)

    # ---- samples ----
    def _offline_scan(self, name: str, frame_id: str) -> np.ndarray:
        folder = self.offline_dirs[name]
        for path in (folder / "training" / "velodyne" / f"{frame_id}.bin",
                     folder / f"{frame_id}.bin"):
            if path.is_file():
                return read_points(path)
        raise InputError(f"{folder}: no pseudo scan of frame {frame_id} (looked for "
                         f"training/velodyne/{frame_id}.bin and {frame_id}.bin)")

    def _labels(self, raw: np.ndarray, ring: Optional[np.ndarray], frame_id: str) -> np.ndarray:
        """The frame's beam labels by ``beam_labels`` (read labels as they are: a camera-cropped
        scan may miss whole lasers, which ``label_beams`` rejects as a failed labelling)."""
        return self.beam_labels.labels(raw, self.stage.source_beams, ring,
                                       seed=frame_seed(frame_id, self.seed),
                                       source=f"frame {frame_id}", labeller=self.labeller)

    def _pseudo_scans(self, frame: RawFrame, stages: Sequence[Stage]
                      ) -> Dict[str, Dict[str, Any]]:
        """Per stage, the kept rows (and ring) of the frame's raw scene, before the FOV filter
        and augmentation."""
        frame_id = frame.frame_id
        scans: Dict[str, Dict[str, Any]] = {}
        online = [st for st in stages if st.name not in self.offline_dirs]
        for st in stages:
            if st.name in self.offline_dirs:
                scans[st.name] = {"points": self._offline_scan(st.name, frame_id)}
        if online:
            raw, ring = frame.points, frame.ring
            labels = self._labels(raw, ring, frame_id)
            for st in online:
                keep = select_points(raw, labels, st, seed=frame_seed(frame_id, self.seed),
                                     source=f"frame {frame_id}")
                scans[st.name] = {"points": raw[keep]}
                if ring is not None:
                    scans[st.name]["ring"] = ring[keep]
        return scans

    def _finish(self, scan: Dict[str, Any], like: Mapping[str, Any], stream: int
                ) -> Dict[str, Any]:
        """FOV filter, SHIFT_COOR, the frame's augmentation replayed, features and the point
        processor."""
        frame_id = like["frame_id"]
        base = self.base
        if base.fov_points_only:
            inside = fov_mask(scan["points"], base.get_calib(frame_id), base.image_shape)
            take_points(scan, np.flatnonzero(inside))
        scan["points"] = base.shifted(scan["points"])
        record: AugmentationRecord = like["aug_record"]
        points, kept = record.replay_indexed(scan["points"])
        take_points(scan, kept)
        scan["points"] = base.encoder(points).astype(np.float32)
        scan.update(frame_id=frame_id, gt_boxes=like["gt_boxes"].copy(),
                    gt_names=like["gt_names"].copy(), aug_record=record,
                    use_lead_xyz=like["use_lead_xyz"])
        rng = np.random.default_rng([frame_seed(frame_id, self.seed), stream])
        return base.processor(scan, rng)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        rng = self.base.sample_rng(index)  # one stream, as base[index]: the same paste and sample
        frame = self.base.raw_frame(index, rng)
        full = self.base.sample_from_frame(frame, rng)
        wanted = [self.stage] + ([self.teacher_stage] if self.with_teacher and
                                 self.teacher_stage is not None else [])
        scans = self._pseudo_scans(frame, wanted)
        student = self._finish(scans[self.stage.name], full, 0)
        if not self.with_teacher:
            return student
        student["teacher"] = full if self.teacher_stage is None else \
            self._finish(scans[self.teacher_stage.name], full, 1)
        return student


def collate_paired(samples: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """``collate_batch`` of the student samples, plus ``teacher``: the collated teacher samples'
    detector inputs and gt_boxes (:data:`TEACHER_KEYS`) when the samples carry teachers."""
    from st3d_plugin.data.collate import collate_batch  # torch: not in loader workers' imports

    batch = collate_batch(samples)
    if samples and all("teacher" in s for s in samples):
        teacher = collate_batch([s["teacher"] for s in samples])
        batch["teacher"] = {key: teacher[key] for key in TEACHER_KEYS}
    return batch


def paired_loader(loader: "DataLoader", dataset: MiddleDomainDataset) -> "DataLoader":
    """A loader like ``loader`` (from ``build_dataloader`` over ``dataset.base``: same sampler,
    workers, seeding) that yields paired batches of ``dataset``."""
    from torch.utils.data import DataLoader

    if len(dataset) != len(loader.dataset):
        raise InputError(f"the paired dataset has {len(dataset)} frames, the loader's "
                         f"{len(loader.dataset)}: wrap the loader's own dataset")
    return DataLoader(dataset, batch_size=loader.batch_size, sampler=loader.sampler,
                      num_workers=loader.num_workers, collate_fn=collate_paired,
                      pin_memory=loader.pin_memory, drop_last=loader.drop_last,
                      persistent_workers=loader.persistent_workers,
                      worker_init_fn=loader.worker_init_fn)
