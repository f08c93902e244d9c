"""Build pcdet's KITTI info files and ground-truth database with ST3D's own code.

``python -m st3d_plugin.integrations.st3d_infos DATA_PATH [--classes Car ...]``, run from the
checkout's ``tools/`` with the checkout on ``PYTHONPATH``, calls ST3D's
``pcdet.datasets.kitti.kitti_dataset.create_kitti_infos`` on ``DATA_PATH`` (a KITTI root:
ImageSets, training/{velodyne,calib,label_2,image_2}), as ST3D's documented
``python -m pcdet.datasets.kitti.kitti_dataset create_kitti_infos ...`` does. That command cannot
run as shipped: it reads its YAML with ``yaml.load`` and no Loader, which PyYAML 6 refuses, and
``create_groundtruth_database`` uses ``Path``, which the module imports only under ``__main__``.
Here the dataset config is read with ``yaml.safe_load`` and the module is given ``Path``;
everything else is ST3D's.
"""
from __future__ import annotations

import argparse
import importlib
import pathlib
from typing import Optional, Sequence

import yaml
from easydict import EasyDict

DATASET_CONFIG = "cfgs/dataset_configs/kitti_dataset.yaml"  # under tools/, ST3D's own


def build_kitti_infos(data_path: pathlib.Path, classes: Sequence[str],
                      dataset_config: str = DATASET_CONFIG, workers: int = 1) -> None:
    """ST3D's create_kitti_infos on ``data_path`` (infos and gt database written there)."""
    module = importlib.import_module("pcdet.datasets.kitti.kitti_dataset")
    if not hasattr(module, "Path"):
        module.Path = pathlib.Path  # used by create_groundtruth_database, imported in __main__ only
    with open(dataset_config) as handle:
        config = EasyDict(yaml.safe_load(handle))
    root = pathlib.Path(data_path).resolve()
    module.create_kitti_infos(dataset_cfg=config, class_names=list(classes), data_path=root,
                              save_path=root, workers=workers)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m st3d_plugin.integrations.st3d_infos",
        description="ST3D's KITTI infos and gt database for DATA_PATH (run from ST3D's tools/)")
    parser.add_argument("data_path", type=pathlib.Path)
    parser.add_argument("--classes", nargs="+", default=["Car", "Pedestrian", "Cyclist"])
    parser.add_argument("--dataset-config", default=DATASET_CONFIG)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    build_kitti_infos(args.data_path, args.classes, args.dataset_config, args.workers)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
