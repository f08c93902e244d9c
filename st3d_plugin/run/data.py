"""The data of a setting: the simulated preset (made once and reused), the frame subsets a run
preset asks for, and the data's identity for the steps' identities."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional

from st3d_plugin.fileio import PathLike, atomic_write_text
from st3d_plugin.identity import digest
from st3d_plugin.run.presets import FRAME_KEYS, RunPreset, Setting
from st3d_plugin.sim.presets import MANIFEST, ensure_preset, preset_frames, preset_root


def subset_split(root: Path, split: str, count: Optional[int]) -> str:
    """The split of the first ``count`` frames of ``split`` (written once as
    ImageSets/<split>_first<count>.txt beside it); ``split`` itself when it has no more."""
    frames = (root / "ImageSets" / f"{split}.txt").read_text().split()
    if count is None or count >= len(frames):
        return split
    name = f"{split}_first{count}"
    path = root / "ImageSets" / f"{name}.txt"
    text = "\n".join(frames[:count]) + "\n"
    if not path.is_file() or path.read_text() != text:
        atomic_write_text(path, text)
    return name


@dataclass(frozen=True)
class Data:
    """Where a setting's frames are and which splits each role uses."""

    source_root: Path
    target_root: Path
    source_train: str
    target_train: str
    val: str
    counts: Dict[str, int]  # FRAME_KEYS -> frames used
    # a real target's oracle trains on as many target frames as the source model had
    oracle_train: str
    identity: str  # digest of the simulated preset's manifest: the frames' definition


def prepare_data(setting: Setting, preset: RunPreset, data_dir: Optional[PathLike],
                 workers: int, progress: bool) -> Data:
    """Simulate (or reuse) the setting's preset and write the frame subsets."""
    roots = ensure_preset(setting.sim_preset, preset.sim_size, data_dir, workers=workers,
                          progress=progress)
    source = roots["source"]
    target = roots.get("target", source)
    sizes = preset_frames(setting.sim_preset, preset.sim_size)
    frames = preset.frames
    val = subset_split(target, "val", frames["VAL"])
    if target != source:
        subset_split(source, "val", frames["VAL"])  # the LD runner reads the name from both
    counts = {key: min(frames[key] or sizes[split], sizes[split])
              for key, split in zip(FRAME_KEYS, ("train", "train", "val"))}
    manifest = preset_root(setting.sim_preset, preset.sim_size, data_dir) / MANIFEST
    return Data(source, target, subset_split(source, "train", frames["SOURCE_TRAIN"]),
                subset_split(target, "train", frames["TARGET_TRAIN"]), val, counts,
                subset_split(target, "train", frames["SOURCE_TRAIN"]),
                digest(json.loads(manifest.read_text())))
