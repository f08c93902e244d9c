"""``st3d-ld smoke ST3D_DIR --detector D``: the user's whole path through a real ST3D checkout,
small enough for a CPU in a few minutes.

In a temporary copy of the checkout (the given one is never written to):

1. ``st3d-ld patch --cpu --kitti-configs`` (the ``--pretrain`` edit, the CUDA-free runtime and the
   Car-only KITTI configs); a simulated KITTI-layout set from the HDL-64E-like sensor
   (``data/kitti``, with the blank camera images and the empty test split ST3D's info builder
   reads); its infos and ground-truth database built by ST3D's own ``create_kitti_infos``; the
   16* copy written by ``st3d-ld beams downsample`` (``data/kitti_16s``);
2. ST3D's ``tools/train.py`` on the 64-beam source (source only), which also evaluates the model
   on its own val split;
3. ``tools/train.py --pretrain lidar_distill --pretrained_model SOURCE``: two distillation stages
   64 -> 32 -> 16* with their mimic loss, then ST3D's self-training on the unlabelled 16* train
   split long enough for pseudo labels twice, so the memory ensemble merges them once;
4. ``tools/test.py`` on the self-trained checkpoint with ST3D's KITTI evaluation on the 16* val
   split.

The configs of the run (``tools/cfgs/st3d-ld-smoke/``) are the written Car-only configs with a
smaller point-cloud range (and proposal NMS sizes in proportion), a batch of 2, low score bands
and at most 20 boxes a frame (a model trained for seconds scores low: ST3D redraws frames
without pseudo labels, forever if there are none) and the curriculum step early. :func:`run_smoke` returns one dict (``--json``): ``source``, ``lidar_distill.stages``
(one entry per stage with its mean ``loss_mimic``), ``self_training.memory_ensemble_updates``,
``eval.AP_BEV`` / ``eval.AP_3D`` (Car, R40, moderate, IoU 0.7) and ``seconds``.
"""
from __future__ import annotations

import copy
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import yaml

from st3d_plugin.config import read_yaml_mapping
from st3d_plugin.errors import InputError
from st3d_plugin.fileio import atomic_write_bytes, atomic_write_text
from st3d_plugin.integrations.st3d_kitti_configs import (config_name, source_config_name,
                                                        write_kitti_configs)
from st3d_plugin.integrations.st3d_patch import apply_patch, checkout_root
from st3d_plugin.sim.camera import Camera
from st3d_plugin.sim.dataset import generate, train_val_splits

SMOKE_DIR = "cfgs/st3d-ld-smoke"  # under tools/ of the copy
EXTRA_TAG = "smoke"
MODE, MODE_SUFFIX = "16*", "16s"
SENSOR = "kitti_hdl64e"
COPY_IGNORED = ("output", "data", ".git", "__pycache__", "*.pth", "*.pkl")


@dataclass(frozen=True)
class SmokeDetector:
    """A detector of the smoke: its name in our KITTI configs and the point-cloud range it
    runs on (a multiple of its voxel grid's strides)."""

    name: str
    point_cloud_range: Sequence[float]


DETECTORS = {
    "pointpillar": SmokeDetector("pointpillar", (0.0, -10.24, -3.0, 30.72, 10.24, 1.0)),
    "second_iou": SmokeDetector("secondiou", (0.0, -10.0, -3.0, 32.0, 10.0, 1.0)),
}


@dataclass(frozen=True)
class SmokeSettings:
    """Sizes of the run; the defaults finish in a few minutes on 2 cores."""

    train_frames: int = 6
    val_frames: int = 4
    source_epochs: int = 3
    stage_epochs: int = 1
    self_train_epochs: int = 2  # pseudo labels at epochs 0 and 1: one memory-ensemble update
    batch_size: int = 2
    seed: int = 0
    # A model trained for seconds scores low, and ST3D redraws a frame without pseudo labels
    # until it finds one, forever when no frame has any: every kept box is at least "ignored".
    score_band: float = 0.2  # SELF_TRAIN.SCORE_THRESH: above it a pseudo label is positive
    negative_band: float = 0.01  # SELF_TRAIN.NEG_THRESH: below it a box is dropped
    post_score_thresh: float = 0.01  # MODEL.POST_PROCESSING.SCORE_THRESH
    post_max_boxes: int = 20  # MODEL.POST_PROCESSING.NMS_CONFIG.NMS_POST_MAXSIZE
    # boxes entering proposal NMS (ROI heads, distillation): 9000 of KITTI's ~70k anchors, about
    # as many of the small range's ~8k
    proposals: int = 1024


class SmokeError(RuntimeError):
    """A phase failed; the message names it, its command and the end of its log."""


def write_blank_png(path: Path, width: int, height: int) -> None:
    """An 8-bit greyscale PNG of zeros: what ST3D's info builder reads of a camera image (its
    shape). Written by hand to keep the simulator's output free of an image library."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return len(data).to_bytes(4, "big") + body + zlib.crc32(body).to_bytes(4, "big")

    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])
    rows = b"".join(b"\x00" + bytes(width) for _ in range(height))
    atomic_write_bytes(path, b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
                       + chunk(b"IDAT", zlib.compress(rows, 9)) + chunk(b"IEND", b""))


def copy_checkout(source: Path, destination: Path) -> Path:
    """A writable copy of the checkout, without outputs, data or checkpoints."""
    shutil.copytree(source, destination, ignore=shutil.ignore_patterns(*COPY_IGNORED),
                    symlinks=True)
    for path in [destination, *destination.rglob("*")]:  # a read-only checkout copies read-only
        if not path.is_symlink():
            path.chmod(path.stat().st_mode | 0o200)
    return destination


def _simulate(root: Path, settings: SmokeSettings) -> None:
    frames = settings.train_frames + settings.val_frames
    splits = train_val_splits(frames, settings.val_frames / frames)
    generate(root, SENSOR, splits, settings.seed, crop="sector", progress=False)
    camera = Camera()
    for velodyne in sorted((root / "training" / "velodyne").glob("*.bin")):
        write_blank_png(root / "training" / "image_2" / f"{velodyne.stem}.png", camera.width,
                        camera.height)
    atomic_write_text(root / "ImageSets" / "test.txt", "")  # create_kitti_infos reads it


def _render(path: Path, config: dict, note: str) -> None:
    atomic_write_text(path, f"# st3d-ld smoke: {note}\n" + yaml.safe_dump(config, sort_keys=False))


def write_smoke_configs(tools: Path, detector: SmokeDetector, settings: SmokeSettings
                        ) -> Dict[str, str]:
    """The run's three configs, from the Car-only KITTI configs written into ``tools``: ST3D's
    source config, ST3D's self-training config and our --pretrain_cfg. Returns their paths as
    train.py takes them (relative to tools/; the pretrain config absolute)."""
    pc_range = [float(v) for v in detector.point_cloud_range]
    names = {"source": f"{SMOKE_DIR}/{detector.name}_car.yaml",
             "st3d": f"{SMOKE_DIR}/{detector.name}_st3d_{MODE_SUFFIX}.yaml"}
    source = read_yaml_mapping(tools / source_config_name(detector.name), "an ST3D config")
    source["DATA_CONFIG"]["POINT_CLOUD_RANGE"] = pc_range
    post = source["MODEL"]["POST_PROCESSING"]
    post["SCORE_THRESH"] = settings.post_score_thresh
    post["NMS_CONFIG"]["NMS_POST_MAXSIZE"] = settings.post_max_boxes
    for nms in source["MODEL"].get("ROI_HEAD", {}).get("NMS_CONFIG", {}).values():
        nms["NMS_PRE_MAXSIZE"] = min(nms["NMS_PRE_MAXSIZE"], settings.proposals)
    source["OPTIMIZATION"]["BATCH_SIZE_PER_GPU"] = settings.batch_size
    _render(tools / names["source"], source, "Car-only source model on a small range")

    st3d = read_yaml_mapping(tools / config_name(detector.name, MODE_SUFFIX), "an ST3D config")
    for block in ("DATA_CONFIG", "DATA_CONFIG_TAR"):
        st3d[block]["POINT_CLOUD_RANGE"] = pc_range
    st3d["MODEL"] = copy.deepcopy(source["MODEL"])
    st3d["OPTIMIZATION"]["BATCH_SIZE_PER_GPU"] = settings.batch_size
    self_train = st3d["SELF_TRAIN"]
    self_train["SCORE_THRESH"] = [settings.score_band]
    self_train["NEG_THRESH"] = [settings.negative_band]
    self_train["UPDATE_PSEUDO_LABEL"] = [0, 1]
    self_train["UPDATE_PSEUDO_LABEL_INTERVAL"] = 2
    self_train["PROG_AUG"]["UPDATE_AUG"] = [1]
    _render(tools / names["st3d"], st3d, f"Car-only ST3D self-training on {MODE}")

    pretrain = {
        "_BASE_CONFIG_": f"pcdet/kitti/{detector.name}_ld_st3d_{MODE_SUFFIX}.yaml",
        "ST3D_BASE": names["st3d"],
        "PRETRAIN_ST3D_CFG": names["source"],
        "LIDAR_DISTILL": {"STAGE_EPOCHS": [settings.source_epochs, settings.stage_epochs,
                                           settings.stage_epochs],
                          "DISTILL": {"NMS_PRE_MAXSIZE": settings.proposals}},
    }
    names["pretrain"] = str((tools / SMOKE_DIR / f"{detector.name}_ld_st3d_{MODE_SUFFIX}.yaml")
                            .resolve())
    _render(Path(names["pretrain"]), pretrain, "LiDAR Distillation 64 -> 32 -> 16*")
    return names


# -- running phases -------------------------------------------------------------------------
def environment(root: Path) -> Dict[str, str]:
    """The phases' environment: the copy importable as ``pcdet``; numba's JIT off, since
    compiling ST3D's evaluation costs 15 s a process while interpreting it on a few frames
    takes a second (same code, same numbers)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("NUMBA_DISABLE_JIT", "1")
    return env


def _tail(path: Path, lines: int = 40) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no log)"
    text = re.sub(r"[^\n]*\r", "", text)  # progress-bar redraws
    return "\n".join(text.splitlines()[-lines:])


def run_phase(name: str, command: List[str], cwd: Path, env: Dict[str, str], log: Path,
              done: Optional[Callable[[], bool]] = None) -> float:
    """Run one phase's command with its output in ``log``; its seconds. ``done``: a check that
    the phase's work is complete, after which the process is ended (train.py's closing
    evaluation then only waits 30 s for checkpoints that never come)."""
    start = time.perf_counter()
    with open(log, "w") as handle:
        process = subprocess.Popen(command, cwd=cwd, env=env, stdout=handle,
                                   stderr=subprocess.STDOUT)
        while process.poll() is None:
            if done is not None and done():
                process.terminate()
                process.wait()
                return time.perf_counter() - start
            time.sleep(0.5)
    if process.returncode != 0:
        raise SmokeError(f"phase {name!r} failed (exit {process.returncode}): "
                         f"{' '.join(command)}\n(cwd {cwd}; log {log})\n{_tail(log)}")
    return time.perf_counter() - start


def _evaluated(record: Path, epoch: int) -> Callable[[], bool]:
    """train.py has evaluated checkpoint ``epoch`` (its eval list names it)."""
    def check() -> bool:
        try:
            return str(epoch) in record.read_text().split()
        except OSError:
            return False
    return check


# -- reading results ------------------------------------------------------------------------
AP_BLOCK = re.compile(r"Car AP_R40@0\.70, 0\.70, 0\.70:\s*\n(?:.*\n){0,3}?"
                      r"bev\s+AP:([\d.]+), ([\d.]+), ([\d.]+)\s*\n"
                      r"3d\s+AP:([\d.]+), ([\d.]+), ([\d.]+)")


def kitti_ap(log: Path) -> Dict[str, float]:
    """Car AP_R40 moderate (IoU 0.7) BEV and 3-D from the last evaluation an ST3D log holds."""
    matches = AP_BLOCK.findall(log.read_text(errors="replace")) if log.is_file() else []
    if not matches:
        raise SmokeError(f"{log}: no 'Car AP_R40@0.70, 0.70, 0.70' evaluation block\n"
                         f"{_tail(log)}")
    last = matches[-1]
    return {"AP_BEV": float(last[1]), "AP_3D": float(last[4])}


def _newest(folder: Path, pattern: str) -> Path:
    found = sorted(folder.glob(pattern), key=lambda p: p.stat().st_mtime)
    if not found:
        raise SmokeError(f"{folder}: no {pattern}")
    return found[-1]


def _stages(run_dir: Path) -> List[Dict[str, Any]]:
    from st3d_plugin.integrations.pcdet_stages import SUMMARY_NAME  # torch: only when read

    stages = []
    for path in sorted((run_dir / "lidar_distill").glob(f"stage_*/{SUMMARY_NAME}")):
        record = json.loads(path.read_text())
        stages.append({"stage": record["stage"], "epochs": record["epochs"],
                       "frames": record["frames"], "checkpoint": record["checkpoint"],
                       "loss_mimic": record["losses"].get("loss_mimic"),
                       "loss_det": record["losses"].get("loss_det")})
    return stages


def _pseudo_label_rounds(ps_dir: Path) -> List[int]:
    epochs = [int(m.group(1)) for p in ps_dir.glob("ps_label_e*.pkl")
              if (m := re.fullmatch(r"ps_label_e(\d+)\.pkl", p.name))]
    return sorted(epochs)


# -- the run --------------------------------------------------------------------------------
def run_smoke(st3d_dir: os.PathLike | str, detector: str,
              settings: SmokeSettings = SmokeSettings(), *, workdir: Optional[Path] = None,
              keep: bool = False, say: Callable[[str], None] = lambda line: None
              ) -> Dict[str, Any]:
    """Run every phase (module docstring) in a copy of ``st3d_dir``; the results as one dict.
    The copy lives under ``workdir`` (default: a temporary folder, removed afterwards unless
    ``keep`` or a phase failed)."""
    if detector not in DETECTORS:
        raise InputError(f"--detector {detector!r}: known {sorted(DETECTORS)}")
    spec = DETECTORS[detector]
    given = checkout_root(st3d_dir)
    base = Path(tempfile.mkdtemp(prefix=f"st3d-ld-smoke-{detector}-", dir=workdir))
    start = time.perf_counter()
    failed = True
    try:
        report = _run(given, base, spec, settings, say)
        report["seconds"] = round(time.perf_counter() - start, 1)
        report["workdir"] = str(base) if keep else None
        failed = False
        return report
    finally:
        if failed:
            say(f"kept for inspection: {base}")
        elif not keep:
            shutil.rmtree(base, ignore_errors=True)


def prepare_checkout(given: Path, base: Path, settings: SmokeSettings = SmokeSettings(),
                     say: Callable[[str], None] = lambda line: None) -> Path:
    """Phase 1: ``base/st3d``, a copy of the checkout patched (--cpu, --kitti-configs) with
    ``data/kitti`` (simulated, ST3D's infos) and ``data/kitti_16s`` beside it; its logs in
    ``base/logs``. Returns the copy."""
    root = copy_checkout(given, base / "st3d")
    logs = base / "logs"
    logs.mkdir(exist_ok=True)
    env = environment(root)
    python = sys.executable
    say(f"prepare: {root} (patch --cpu --kitti-configs, simulate, infos, {MODE} copy)")
    apply_patch(root, cpu=True)
    write_kitti_configs(root)
    data = root / "data" / "kitti"
    _simulate(data, settings)
    run_phase("infos", [python, "-m", "st3d_plugin.integrations.st3d_infos", str(data),
                        "--classes", "Car", "Pedestrian", "Cyclist"], root / "tools", env,
              logs / "infos.log")
    run_phase("thin", [python, "-m", "st3d_plugin.cli.main", "beams", "downsample", str(data),
                       "--mode", MODE, "--output", str(root / "data" / f"kitti_{MODE_SUFFIX}"),
                       "--workers", "1"], root / "tools", env, logs / "thin.log")
    return root


def _run(given: Path, base: Path, spec: SmokeDetector, settings: SmokeSettings,
         say: Callable[[str], None]) -> Dict[str, Any]:
    phase_seconds: Dict[str, float] = {}
    begin = time.perf_counter()
    root = prepare_checkout(given, base, settings, say)
    tools = root / "tools"
    logs = base / "logs"
    env = environment(root)
    python = sys.executable
    names = write_smoke_configs(tools, spec, settings)
    phase_seconds["prepare"] = time.perf_counter() - begin
    common = ["--batch_size", str(settings.batch_size), "--workers", "0", "--extra_tag",
              EXTRA_TAG, "--fix_random_seed", "--num_epochs_to_eval", "0"]

    say(f"source: tools/train.py --cfg_file {names['source']} ({settings.source_epochs} epochs)")
    source_dir = root / "output" / Path(names["source"]).parent.name / \
        Path(names["source"]).stem / EXTRA_TAG
    source_ckpt = source_dir / "ckpt" / f"checkpoint_epoch_{settings.source_epochs}.pth"
    phase_seconds["source"] = run_phase(
        "source", [python, "train.py", "--cfg_file", names["source"], "--epochs",
                   str(settings.source_epochs), *common], tools, env, logs / "source.log",
        done=_evaluated(source_dir / "eval" / "eval_with_train" / "eval_list_val.txt",
                        settings.source_epochs))
    source_ap = kitti_ap(_newest(source_dir, "log_train_*.txt"))

    say(f"lidar_distill + self-training: tools/train.py --cfg_file {names['st3d']} --pretrain "
        f"lidar_distill ({settings.self_train_epochs} epochs)")
    st_dir = root / "output" / Path(names["st3d"]).parent.name / Path(names["st3d"]).stem / \
        EXTRA_TAG
    phase_seconds["lidar_distill_self_training"] = run_phase(
        "lidar_distill + self-training",
        [python, "train.py", "--cfg_file", names["st3d"], "--pretrain", "lidar_distill",
         "--pretrain_cfg", names["pretrain"], "--pretrained_model", str(source_ckpt),
         "--epochs", str(settings.self_train_epochs), *common], tools, env,
        logs / "lidar_distill_self_training.log",
        done=_evaluated(st_dir / "eval" / "eval_with_train" / "eval_list_val.txt",
                        settings.self_train_epochs))
    rounds = _pseudo_label_rounds(st_dir / "ps_label")
    stages = _stages(st_dir)

    final = st_dir / "ckpt" / f"checkpoint_epoch_{settings.self_train_epochs}.pth"
    say(f"test: tools/test.py --cfg_file {names['st3d']} --ckpt {final.name}")
    phase_seconds["test"] = run_phase(
        "test", [python, "test.py", "--cfg_file", names["st3d"], "--ckpt", str(final),
                 "--batch_size", str(settings.batch_size), "--workers", "0", "--extra_tag",
                 EXTRA_TAG], tools, env, logs / "test.log")
    eval_dir = st_dir / "eval" / f"epoch_{settings.self_train_epochs}" / "val" / "default"
    test_ap = kitti_ap(_newest(eval_dir, "log_eval_*.txt"))
    return {
        "detector": spec.name,
        "st3d_dir": str(given),
        "frames": {"train": settings.train_frames, "val": settings.val_frames},
        "source": {"checkpoint_epochs": settings.source_epochs, "split": "val (64 beams)",
                   **source_ap},
        "lidar_distill": {"stages": stages, "final": str(st_dir / "lidar_distill" /
                                                         "final.pth")},
        "self_training": {"epochs": settings.self_train_epochs,
                          "pseudo_label_epochs": rounds,
                          "memory_ensemble_updates": sum(1 for e in rounds if e > 0)},
        "eval": {"split": f"val ({MODE})", "checkpoint": str(final), **test_ap},
        "phase_seconds": {k: round(v, 1) for k, v in phase_seconds.items()},
    }
