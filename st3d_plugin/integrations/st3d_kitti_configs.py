"""ST3D self-training configs for KITTI thinned to 32, 32*, 16 and 16* beams, written into an ST3D
checkout (``st3d-ld patch ST3D_DIR --kitti-configs``).

ST3D's own self-training configs are cross-dataset; the paper's single-dataset setting needs
KITTI as its own target, thinned. Each file is the checkout's ``cfgs/kitti_models/<model>.yaml``
(read there, so nothing of ST3D's is stored here) plus the blocks of
``patches/kitti_st3d_self_train.yaml`` (our DATA_CONFIG_TAR on the thinned copy, OPTIMIZATION and
SELF_TRAIN), as ``tools/cfgs/kitti-ld_models/<detector>_st3d_<mode>.yaml``. A marker line tells
our files from the user's: only marked files are rewritten or removed, and a rewrite that would
change nothing writes nothing.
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

BLOCKS = Path(__file__).resolve().parents[2] / "patches" / "kitti_st3d_self_train.yaml"
CONFIG_DIR = "cfgs/kitti-ld_models"  # under tools/, where ST3D keeps its cfgs
# our detector names (configs/pcdet/kitti/<detector>_ld_*.yaml) -> ST3D's cfgs/kitti_models/ files
KITTI_MODELS = {"pointpillar": "pointpillar", "secondiou": "second_iou", "pvrcnn": "pv_rcnn"}
# file-name suffix -> mode of `st3d-ld beams` (and of the thinned copy data/kitti_<suffix>)
KITTI_MODES = {"32": "32", "32s": "32*", "16": "16", "16s": "16*"}
MARKER = "# Written by `st3d-ld patch --kitti-configs` (st3d_plugin)"


@dataclass(frozen=True)
class ConfigResult:
    path: Path
    status: str  # written, unchanged, removed, absent


def config_name(detector: str, suffix: str) -> str:
    """The file's path under tools/, as ST3D's --cfg_file and our leaves' ST3D_BASE give it."""
    return f"{CONFIG_DIR}/{detector}_st3d_{suffix}.yaml"


def render_config(source: dict, source_name: str, blocks: dict, suffix: str) -> str:
    """One self-training config: ST3D's source config with our target, schedule and bands."""
    classes = source.get("CLASS_NAMES")
    bands = blocks["SELF_TRAIN"]["SCORE_THRESH"]
    if not isinstance(classes, list) or len(classes) != len(bands):
        raise InputError(f"{source_name}: CLASS_NAMES={classes!r}, but {BLOCKS.name} sets "
                         f"{len(bands)} score bands (one per class of ST3D's KITTI models)")
    config = copy.deepcopy(source)
    target = copy.deepcopy(blocks["DATA_CONFIG_TAR"])
    target["DATA_PATH"] = target["DATA_PATH"].format(mode=suffix)
    target["CLASS_NAMES"] = list(classes)
    config["DATA_CONFIG_TAR"] = target
    config["OPTIMIZATION"] = {**source.get("OPTIMIZATION", {}), **blocks["OPTIMIZATION"]}
    config["SELF_TRAIN"] = copy.deepcopy(blocks["SELF_TRAIN"])
    header = (f"{MARKER} from {source_name} and patches/{BLOCKS.name}:\n"
              f"# ST3D self-training on KITTI thinned to {KITTI_MODES[suffix]} "
              f"({target['DATA_PATH']}). `st3d-ld patch --revert --kitti-configs` removes it.\n")
    return header + yaml.safe_dump(config, sort_keys=False)


def _ours(path: Path) -> bool:
    try:
        return path.read_text().startswith(MARKER)
    except (OSError, UnicodeDecodeError):
        return False


def write_kitti_configs(st3d_dir: os.PathLike | str) -> List[ConfigResult]:
    """Write the twelve configs (three detectors x four modes); refuses to replace a file that
    is not ours, and writes nothing when one of ST3D's kitti_models files is missing."""
    tools = target_path(st3d_dir).parent  # ST3D_DIR/tools, checked
    blocks = read_yaml_mapping(BLOCKS)
    sources: Dict[str, dict] = {}
    for detector, model in KITTI_MODELS.items():
        path = tools / "cfgs" / "kitti_models" / f"{model}.yaml"
        if not path.is_file():
            raise InputError(f"{path}: missing; the KITTI configs are made from ST3D's "
                             "cfgs/kitti_models/ files; nothing written")
        sources[detector] = read_yaml_mapping(path)
    rendered = {tools / config_name(detector, suffix):
                render_config(sources[detector], f"cfgs/kitti_models/{model}.yaml", blocks, suffix)
                for detector, model in KITTI_MODELS.items() for suffix in KITTI_MODES}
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
    for detector in KITTI_MODELS:
        for suffix in KITTI_MODES:
            path = tools / config_name(detector, suffix)
            if _ours(path):
                path.unlink()
                results.append(ConfigResult(path, "removed"))
            else:
                results.append(ConfigResult(path, "absent" if not path.exists() else "kept"))
    folder = tools / CONFIG_DIR
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    return results
