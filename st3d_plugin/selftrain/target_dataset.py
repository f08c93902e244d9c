"""The unlabelled target as self-training sees it: its frames with pseudo labels in place of
their label files, plus an un-augmented view of the same frames to label them from.

The data layer knows nothing of self-training: a :class:`PseudoLabelSource` over the current
bank is handed to ``KittiDataset.set_label_source``, so pseudo boxes replace ``gt_boxes``
*before* augmentation and ignored boxes keep their negative class ids (the detector's target
assigner gives them no loss). ``DATA_CONFIG_TAR`` is an ordinary dataset config (ST3D's key);
our one addition, ``PSEUDO_BEAMS: {SOURCE_PROFILE, MODE, BEAM_LABELS}``, makes the target a pseudo
low-beam version of those frames (the paper's 64 -> 16* setting, where no real 16-beam scans
exist): the beam toolkit drops beams online, as the distillation's middle domain does, its beam
labels read as every ``BEAM_LABELS`` is (:mod:`st3d_plugin.beams.label_source`).

The training loader has non-persistent workers: they start each epoch from the main process's
dataset, so a bank refreshed between epochs reaches them.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np
from torch.utils.data import DataLoader

from st3d_plugin.beams.label_source import DEFAULT_BEAM_LABELS, BeamLabelSource
from st3d_plugin.beams.plan import Stage, parse_mode
from st3d_plugin.beams.profiles import load_profile
from st3d_plugin.data.kitti_dataset import KittiDataset
from st3d_plugin.data.loader import build_dataloader
from st3d_plugin.data.paired import MiddleDomainDataset, paired_loader
from st3d_plugin.errors import InputError
from st3d_plugin.selftrain.pseudo_labels import PseudoLabelBank

PSEUDO_BEAMS_KEYS = ("SOURCE_PROFILE", "MODE", "BEAM_LABELS")


class PseudoLabelSource:
    """``KittiDataset`` label source: a frame's pseudo boxes (positives and ignored) from a bank."""

    def __init__(self, bank: PseudoLabelBank) -> None:
        self.bank = bank

    def __call__(self, frame_id: str) -> Tuple[np.ndarray, np.ndarray]:
        if frame_id not in self.bank:
            raise InputError(f"no pseudo labels for target frame {frame_id!r} (the bank holds "
                             f"{len(self.bank)} frames): the bank was made for another split")
        labels = self.bank[frame_id]
        return labels.boxes[:, :7], labels.boxes[:, 7]


@dataclass
class TargetData:
    """The target's loaders: ``train`` (augmented, pseudo-labelled through ``labelled``),
    ``label`` (the same frames un-augmented, for pseudo labelling) and ``test``."""

    labelled: KittiDataset
    train: DataLoader
    label: DataLoader
    test: DataLoader


def parse_pseudo_beams(block: Any, where: str) -> Tuple[Stage, BeamLabelSource]:
    """The stage and beam labels of a ``PSEUDO_BEAMS`` block (``where`` names it in errors)."""
    if not isinstance(block, Mapping) or set(block) - set(PSEUDO_BEAMS_KEYS) or \
            not {"SOURCE_PROFILE", "MODE"} <= set(block):
        raise InputError(f"{where}={block!r} should be a mapping with SOURCE_PROFILE and MODE "
                         "(and optional BEAM_LABELS)")
    stage = parse_mode(str(block["MODE"]), load_profile(block["SOURCE_PROFILE"]).beams)
    return stage, BeamLabelSource.parse(block.get("BEAM_LABELS", DEFAULT_BEAM_LABELS),
                                        f"{where}.BEAM_LABELS")


def split_target_config(data_cfg_tar: Mapping[str, Any]
                        ) -> Tuple[dict, Optional[Stage], Optional[BeamLabelSource]]:
    """(the KittiDataset config, the PSEUDO_BEAMS stage and its beam labels, or None, None)."""
    cfg = copy.deepcopy(dict(data_cfg_tar))
    block = cfg.pop("PSEUDO_BEAMS", None)
    if block is None:
        return cfg, None, None
    return (cfg, *parse_pseudo_beams(block, "DATA_CONFIG_TAR.PSEUDO_BEAMS"))


def low_beam_view(loader: DataLoader, dataset: KittiDataset, stage: Optional[Stage],
                  beam_labels: Optional[BeamLabelSource], seed: int) -> DataLoader:
    """``loader`` over ``dataset`` with each scan thinned to ``stage`` (as is without one)."""
    if stage is None:
        return loader
    return paired_loader(loader, MiddleDomainDataset(dataset, stage, beam_labels=beam_labels,
                                                     with_teacher=False, seed=seed))


def build_target(data_cfg_tar: Mapping[str, Any], class_names: Sequence[str], batch_size: int,
                 workers: int, seed: int, dist: bool = False) -> TargetData:
    """The target loaders of ``DATA_CONFIG_TAR``; ``batch_size`` is per process."""
    cfg, stage, beam_labels = split_target_config(data_cfg_tar)
    labelled, train, _ = build_dataloader(cfg, class_names, batch_size, training=True,
                                          workers=workers, dist=dist, seed=seed,
                                          persistent_workers=False, where="DATA_CONFIG_TAR")
    unaugmented, label, _ = build_dataloader(cfg, class_names, batch_size, training=False,
                                             workers=workers, split=labelled.split, seed=seed,
                                             where="DATA_CONFIG_TAR")
    evaluated, test, _ = build_dataloader(cfg, class_names, batch_size, training=False,
                                          workers=workers, seed=seed, where="DATA_CONFIG_TAR")
    return TargetData(labelled, low_beam_view(train, labelled, stage, beam_labels, seed),
                      low_beam_view(label, unaugmented, stage, beam_labels, seed),
                      low_beam_view(test, evaluated, stage, beam_labels, seed))
