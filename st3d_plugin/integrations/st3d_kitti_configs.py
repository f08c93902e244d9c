"""Car-only ST3D configs for the paper's single-dataset setting, written into an ST3D checkout
(``st3d-ld patch ST3D_DIR --kitti-configs``): KITTI 64 as the source, KITTI thinned to 32, 32*,
16 and 16* beams as the target.

ST3D's own self-training configs are cross-dataset and its ``cfgs/kitti_models`` are 3-class,
while the paper's KITTI figures (and the official repo's ``*_car.yaml`` configs) are Car only.
So for each detector the writer reads the checkout's ``cfgs/kitti_models/<model>.yaml`` (nothing
of ST3D's is stored here) and writes, under ``tools/cfgs/kitti-ld_models/``:

- ``<detector>_car.yaml``: that model for Car alone (one anchor, one class), ground-truth sampling
  off as in the official configs (its database holds 64-beam objects), the source-only and
  distillation config;
- ``<detector>_st3d_<mode>.yaml``: the same plus the blocks of
  ``patches/kitti_st3d_self_train.yaml``: DATA_CONFIG_TAR on the thinned copy, which takes the
  model's own point-cloud range and voxelisation (the source's DATA_CONFIG minus its
  augmentation, so the target's grid is the one the model was built for), ST3D's OPTIMIZATION
  and SELF_TRAIN.

A marker line tells our files from the user's: only marked files are rewritten or removed, and a
rewrite that would change nothing writes nothing.
"""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List

import yaml

from st3d_plugin.config import read_yaml_mapping
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_text
from st3d_plugin.integrations.st3d_patch import target_path
from st3d_plugin.resources import patch_dir

BLOCKS = patch_dir("kitti_st3d_self_train.yaml")
CONFIG_DIR = "cfgs/kitti-ld_models"  # under tools/, where ST3D keeps its cfgs
# our detector names (configs/pcdet/kitti/<detector>_ld_*.yaml) -> ST3D's cfgs/kitti_models/ files
KITTI_MODELS = {"pointpillar": "pointpillar", "secondiou": "second_iou", "pvrcnn": "pv_rcnn"}
# file-name suffix -> mode of `st3d-ld beams` (and of the thinned copy data/kitti_<suffix>)
KITTI_MODES = {"32": "32", "32s": "32*", "16": "16", "16s": "16*"}
CLASS_NAME = "Car"  # the paper's KITTI class
MARKER = "# Written by `st3d-ld patch --kitti-configs` (st3d_plugin)"


@dataclass(frozen=True)
class ConfigResult:
    path: Path
    status: str  # written, unchanged, removed, absent


def config_name(detector: str, suffix: str) -> str:
    """A self-training file's path under tools/, as ST3D's --cfg_file and our leaves'
    ST3D_BASE give it."""
    return f"{CONFIG_DIR}/{detector}_st3d_{suffix}.yaml"


def source_config_name(detector: str) -> str:
    """The Car-only source (and distillation) config's path under tools/."""
    return f"{CONFIG_DIR}/{detector}_car.yaml"


def written_names() -> List[str]:
    """Every file the writer owns, as paths under tools/."""
    return [name for detector in KITTI_MODELS for name in
            (source_config_name(detector), *(config_name(detector, s) for s in KITTI_MODES))]


def car_only(source: dict, source_name: str) -> dict:
    """ST3D's KITTI model for Car alone, ground-truth sampling off (official ``*_car.yaml``)."""
    if CLASS_NAME not in (source.get("CLASS_NAMES") or []):
        raise InputError(f"{source_name}: CLASS_NAMES={source.get('CLASS_NAMES')!r} has no "
                         f"{CLASS_NAME!r}")
    config = copy.deepcopy(source)
    config["CLASS_NAMES"] = [CLASS_NAME]
    head = config.get("MODEL", {}).get("DENSE_HEAD", {})
    if "ANCHOR_GENERATOR_CONFIG" in head:
        head["ANCHOR_GENERATOR_CONFIG"] = [a for a in head["ANCHOR_GENERATOR_CONFIG"]
                                           if a.get("class_name") == CLASS_NAME]
        if not head["ANCHOR_GENERATOR_CONFIG"]:
            raise InputError(f"{source_name}: MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG has no "
                             f"{CLASS_NAME!r} anchor")
    # merged by ST3D into the dataset config's augmentor when the model has none of its own
    data_config = config.setdefault("DATA_CONFIG", {})
    data_config.setdefault("DATA_AUGMENTOR", {})["DISABLE_AUG_LIST"] = ["gt_sampling"]
    return config


def _header(source_name: str, what: str) -> str:
    return (f"{MARKER} from {source_name} and patches/{BLOCKS.name}:\n# {what}. "
            "`st3d-ld patch --revert --kitti-configs` removes it.\n")


def render_source_config(source: dict, source_name: str) -> str:
    """The Car-only source config's text."""
    return _header(source_name, "Car-only source model (KITTI 64 beams)") + \
        yaml.safe_dump(car_only(source, source_name), sort_keys=False)


def render_config(source: dict, source_name: str, blocks: dict, suffix: str) -> str:
    """One self-training config: the Car-only model with our target, schedule and bands."""
    config = car_only(source, source_name)
    bands = blocks["SELF_TRAIN"]["SCORE_THRESH"]
    if len(bands) != 1:
        raise InputError(f"{BLOCKS}: SELF_TRAIN.SCORE_THRESH={bands!r} should hold one band "
                         f"({CLASS_NAME})")
    target = {key: copy.deepcopy(value) for key, value in config["DATA_CONFIG"].items()
              if key != "DATA_AUGMENTOR"}  # the model's range and voxels, the source's base
    target.update(copy.deepcopy(blocks["DATA_CONFIG_TAR"]))
    target["DATA_PATH"] = target["DATA_PATH"].format(mode=suffix)
    target["CLASS_NAMES"] = [CLASS_NAME]
    config["DATA_CONFIG_TAR"] = target
    config["OPTIMIZATION"] = {**source.get("OPTIMIZATION", {}), **blocks["OPTIMIZATION"]}
    config["SELF_TRAIN"] = copy.deepcopy(blocks["SELF_TRAIN"])
    what = (f"Car-only ST3D self-training on KITTI thinned to {KITTI_MODES[suffix]} "
            f"({target['DATA_PATH']})")
    return _header(source_name, what) + yaml.safe_dump(config, sort_keys=False)


def _ours(path: Path) -> bool:
    try:
        return path.read_text().startswith(MARKER)
    except (OSError, UnicodeDecodeError):
        return False


def write_kitti_configs(st3d_dir: os.PathLike | str) -> List[ConfigResult]:
    """Write the fifteen configs (three detectors: a source config and four self-training
    modes); refuses to replace a file that is not ours, and writes nothing when one of ST3D's
    kitti_models files is missing."""
    tools = target_path(st3d_dir).parent  # ST3D_DIR/tools, checked
    blocks = read_yaml_mapping(BLOCKS)
    sources: Dict[str, dict] = {}
    for detector, model in KITTI_MODELS.items():
        path = tools / "cfgs" / "kitti_models" / f"{model}.yaml"
        if not path.is_file():
            raise InputError(f"{path}: missing; the KITTI configs are made from ST3D's "
                             "cfgs/kitti_models/ files; nothing written")
        sources[detector] = read_yaml_mapping(path)
    rendered: Dict[Path, str] = {}
    for detector, model in KITTI_MODELS.items():
        name = f"cfgs/kitti_models/{model}.yaml"
        rendered[tools / source_config_name(detector)] = render_source_config(sources[detector],
                                                                             name)
        for suffix in KITTI_MODES:
            rendered[tools / config_name(detector, suffix)] = render_config(
                sources[detector], name, blocks, suffix)
    foreign = [p for p in rendered if p.exists() and not _ours(p)]
    if foreign:
        raise InputError(f"{foreign[0]}: exists and was not written by st3d-ld; move it away "
                         "(nothing written)")
    results = []
    for path, text in rendered.items():
        if path.is_file() and path.read_text() == text:
            results.append(ConfigResult(path, "unchanged"))
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, text)
        results.append(ConfigResult(path, "written"))
    return results


def remove_kitti_configs(st3d_dir: os.PathLike | str) -> List[ConfigResult]:
    """Remove the files ``write_kitti_configs`` wrote (marked ones only) and their folder once
    empty."""
    tools = target_path(st3d_dir).parent  # ST3D_DIR/tools, checked
    results = []
    for name in written_names():
        path = tools / name
        if _ours(path):
            path.unlink()
            results.append(ConfigResult(path, "removed"))
        else:
            results.append(ConfigResult(path, "absent" if not path.exists() else "kept"))
    folder = tools / CONFIG_DIR
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    return results
