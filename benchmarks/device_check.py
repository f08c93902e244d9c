"""GPU checks of st3d_plugin, for a lent machine with no network (run by device_check.sh).

Each check prints one PASS / FAIL / SKIP line with its time; the summary at the end lists them
all. Exit code 0 when nothing failed, 1 when a check failed, 2 when torch sees no CUDA device.
Everything it needs is in the repository: the data is simulated here (the tiny kitti_like preset)
and the configs are ours. The pcdet check runs only where pcdet is importable.

    python benchmarks/device_check.py [--work DIR] [--skip-ld]
"""
from __future__ import annotations

import argparse
import copy
import importlib
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, List, Tuple

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # ld_toys: the tiny LD overrides the tests use

import numpy as np  # noqa: E402
import torch  # noqa: E402

RESULTS: List[Tuple[str, str, float, str]] = []


def check(name: str) -> Callable[[Callable[..., str]], Callable[..., None]]:
    """Run the decorated function as one check; its return value is the PASS detail."""
    def decorate(fn: Callable[..., str]) -> Callable[..., None]:
        def run(*args: Any) -> None:
            start = time.perf_counter()
            try:
                status, detail = "PASS", fn(*args)
            except Skip as exc:
                status, detail = "SKIP", str(exc)
            except Exception as exc:  # a check's failure is reported, the next check still runs
                status, detail = "FAIL", f"{type(exc).__name__}: {exc}"
                traceback.print_exc()
            seconds = time.perf_counter() - start
            RESULTS.append((name, status, seconds, detail))
            print(f"[{status}] {name} ({seconds:.1f} s): {detail}", flush=True)
        return run
    return decorate


class Skip(Exception):
    pass


def environment() -> bool:
    """Print what this machine has; True when CUDA is usable."""
    print(f"python {sys.version.split()[0]} at {sys.executable}")
    print(f"torch {torch.__version__}, built for CUDA {torch.version.cuda}, "
          f"cuda available: {torch.cuda.is_available()}")
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        print(f"device 0: {props.name}, {props.total_memory / 2 ** 30:.1f} GiB, "
              f"capability {props.major}.{props.minor}, {torch.cuda.device_count()} device(s)")
    for name in ("numpy", "easydict", "yaml", "sklearn", "tqdm", "pcdet", "spconv"):
        try:
            module = importlib.import_module(name)
            print(f"{name}: {getattr(module, '__version__', 'present')}")
        except ImportError as exc:
            print(f"{name}: missing ({exc})")
    return torch.cuda.is_available()



def random_boxes(n: int, generator: torch.Generator) -> torch.Tensor:
    xy = torch.rand(n, 2, generator=generator) * 20
    z = torch.rand(n, 1, generator=generator) * 2 - 1
    size = torch.rand(n, 3, generator=generator) * 3 + 0.5
    heading = (torch.rand(n, 1, generator=generator) * 2 - 1) * np.pi
    return torch.cat([xy, z, size, heading], dim=1)


@check("ops: rotated BEV / 3-D IoU and NMS, CUDA == CPU")
def check_ops(device: torch.device) -> str:
    from st3d_plugin.ops.iou import boxes_bev_iou, boxes_iou3d
    from st3d_plugin.ops.nms import rotated_nms

    gen = torch.Generator().manual_seed(0)
    a, b = random_boxes(300, gen), random_boxes(200, gen)
    worst = 0.0
    for fn in (boxes_bev_iou, boxes_iou3d):
        cpu = fn(a, b)
        gpu = fn(a.to(device), b.to(device)).cpu()
        worst = max(worst, float((cpu - gpu).abs().max()))
    if worst > 1e-4:
        raise AssertionError(f"IoU differs by {worst:.2e} between CPU and CUDA")
    scores = torch.rand(300, generator=gen)
    kept_cpu = rotated_nms(a, scores, 0.3)
    kept_gpu = rotated_nms(a.to(device), scores.to(device), 0.3).cpu()
    if not torch.equal(kept_cpu, kept_gpu):
        raise AssertionError(f"NMS keeps {kept_cpu.numel()} boxes on CPU, {kept_gpu.numel()} "
                             "on CUDA (or other ones)")
    return f"max IoU difference {worst:.1e}; NMS keeps the same {kept_cpu.numel()} of 300"


def tiny_setup(work: Path) -> Dict[str, Any]:
    """Simulate the tiny kitti_like preset and write the tests' tiny LD config on it."""
    from ld_toys import tiny_overrides, write_config
    from st3d_plugin.cli.main import main

    data_dir = work / "sim"
    if not (data_dir / "kitti_like" / "tiny" / "source").is_dir():
        if main(["simulate", "--preset", "kitti_like", "--size", "tiny", "--data-dir",
                 str(data_dir), "--quiet"]) != 0:
            raise RuntimeError("st3d-ld simulate failed")
    source = data_dir / "kitti_like" / "tiny" / "source"
    cfg_file = write_config(work / "ld_tiny.yaml", tiny_overrides(source))
    return {"source": source, "cfg_file": cfg_file}


def tiny_batches(setup: Dict[str, Any]) -> Tuple[Any, Any, Dict[str, Any], Dict[str, Any]]:
    """The tiny config and dataset, one plain batch and one paired (teacher, 16* student)
    batch."""
    from st3d_plugin.beams.plan import parse_mode
    from st3d_plugin.config import load_config
    from st3d_plugin.data.loader import build_dataloader
    from st3d_plugin.data.paired import MiddleDomainDataset, paired_loader

    cfg = load_config(setup["cfg_file"])
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 2, training=True,
                                          workers=0, seed=0)
    paired = MiddleDomainDataset(dataset, parse_mode("16*", 64), beam_labels="ring", seed=0)
    return cfg, dataset, next(iter(loader)), next(iter(paired_loader(loader, paired)))


@check("PointPillars forward / backward on CUDA (and CUDA == CPU forward)")
def check_pointpillars(device: torch.device, setup: Dict[str, Any]) -> str:
    from st3d_plugin.engine.device import batch_to_device
    from st3d_plugin.models.build import build_detector

    cfg, dataset, batch, _ = tiny_batches(setup)
    torch.manual_seed(0)
    model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).to(device)
    model.eval()
    with torch.no_grad():
        gpu = model(batch_to_device(dict(batch), device))["batch_cls_preds"].cpu()
        cpu = copy.deepcopy(model).cpu()(dict(batch))["batch_cls_preds"]
    diff = float((gpu - cpu).abs().max())
    if diff > 1e-3:
        raise AssertionError(f"eval forward differs by {diff:.2e} between CUDA and CPU")
    model.train()
    out = model(batch_to_device(dict(batch), device))
    losses = model.losses(out)
    total = torch.stack(list(losses.values())).sum()
    total.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    if not torch.isfinite(total) or any(g is None or not torch.isfinite(g).all() for g in grads):
        raise AssertionError(f"non-finite loss or gradient: {losses}")
    return (f"losses {', '.join(f'{k}={float(v):.3f}' for k, v in losses.items())}; "
            f"CUDA-CPU forward difference {diff:.1e}")


@check("MimicHook on CUDA (teacher frozen, student gets the gradient)")
def check_mimic(device: torch.device, setup: Dict[str, Any]) -> str:
    from st3d_plugin.distill.mimic import MimicHook
    from st3d_plugin.engine.device import batch_to_device
    from st3d_plugin.models.build import build_detector

    cfg, dataset, _, batch = tiny_batches(setup)
    torch.manual_seed(0)
    student = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).to(device)
    teacher = copy.deepcopy(student)
    with torch.no_grad():
        for param in teacher.parameters():
            param.add_(0.05 * torch.randn_like(param))
    hook = MimicHook(teacher, cfg.LIDAR_DISTILL.DISTILL)
    hook.prepare(device)
    out = student(batch_to_device(dict(batch), device))
    loss = hook.losses(out)["loss_mimic"]
    loss.backward()
    if not torch.isfinite(loss) or float(loss) <= 0:
        raise AssertionError(f"loss_mimic={float(loss)} should be finite and > 0")
    if any(p.grad is not None for p in teacher.parameters()):
        raise AssertionError("the teacher received gradients")
    if not any(p.grad is not None and float(p.grad.abs().sum()) > 0
               for p in student.parameters()):
        raise AssertionError("the student received no gradient")
    return f"loss_mimic={float(loss):.4f}"


@check("tiny LiDAR Distillation run on CUDA (64 -> 32 -> 16*, 1 epoch each)")
def check_tiny_ld(device: torch.device, setup: Dict[str, Any], work: Path) -> str:
    import json

    from st3d_plugin.cli.main import main

    os.chdir(work)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    rc = main(["train", "--cfg_file", str(setup["cfg_file"]), "--pretrain", "lidar_distill",
               "--workers", "2", "--extra_tag", "device_check"])
    if rc != 0:
        raise AssertionError(f"st3d-ld train --pretrain lidar_distill exited {rc}")
    summaries = list((work / "output").rglob("summary.json"))
    if len(summaries) != 1:
        raise AssertionError(f"expected one summary.json under {work / 'output'}, got "
                             f"{summaries}")
    stages = json.loads(summaries[0].read_text())["stages"]
    where = "CPU" if device.type != "cuda" else \
        f"peak {torch.cuda.max_memory_allocated(device) / 2 ** 20:.0f} MiB on {device}"
    if device.type == "cuda" and torch.cuda.max_memory_allocated(device) == 0:
        raise AssertionError("the run allocated nothing on the GPU: it trained on the CPU")
    return f"{len(stages)} stages evaluated: {[s['stage'] for s in stages]}; {where}"


@check("pcdet adapter on a pcdet PointPillar (CUDA)")
def check_pcdet(device: torch.device, setup: Dict[str, Any]) -> str:
    try:
        from pcdet.models import build_network
    except ImportError as exc:
        raise Skip(f"pcdet is not importable here ({exc})") from exc
    from easydict import EasyDict

    from st3d_plugin.distill.mimic import MimicHook
    from st3d_plugin.integrations.pcdet_adapter import PcdetDetectorAdapter

    cfg, ours, _, batch = tiny_batches(setup)
    dataset = EasyDict(class_names=cfg.CLASS_NAMES, grid_size=ours.grid_size,
                       point_cloud_range=ours.point_cloud_range, voxel_size=ours.voxel_size,
                       depth_downsample_factor=None,
                       point_feature_encoder=EasyDict(num_point_features=ours.num_point_features))
    numpy_batch = {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in batch.items()
                   if k != "teacher"}
    numpy_batch["teacher"] = {k: v.numpy() if isinstance(v, torch.Tensor) else v
                              for k, v in batch["teacher"].items()}
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES),
                          dataset=dataset).to(device)
    student = PcdetDetectorAdapter(model)
    teacher = PcdetDetectorAdapter(copy.deepcopy(model))
    hook = MimicHook(teacher, cfg.LIDAR_DISTILL.DISTILL,
                     point_cloud_range=[float(v) for v in ours.point_cloud_range],
                     voxel_size=[float(v) for v in ours.voxel_size])
    hook.prepare(device)
    student.train()
    out = student(numpy_batch)
    losses = {**student.losses(out), **hook.losses(out)}
    torch.stack(list(losses.values())).sum().backward()
    if not all(torch.isfinite(v) for v in losses.values()):
        raise AssertionError(f"non-finite losses {losses}")
    return (f"spatial_features_2d {tuple(out['spatial_features_2d'].shape)}, batch_box_preds "
            f"{tuple(out['batch_box_preds'].shape)}; "
            + ", ".join(f"{k}={float(v):.3f}" for k, v in losses.items()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default=None, help="scratch folder (default: a temp folder)")
    parser.add_argument("--skip-ld", action="store_true", help="leave out the tiny LD run")
    parser.add_argument("--device", choices=("cuda", "cpu"), default="cuda",
                        help="cpu: a dry run of the script itself (CUDA == CPU is then trivial)")
    args = parser.parse_args()
    start = time.perf_counter()
    if not environment() and args.device == "cuda":
        print("SUMMARY: no CUDA device visible to torch; nothing checked\nRESULT: NO CUDA")
        return 2
    device = torch.device("cuda", 0) if args.device == "cuda" else torch.device("cpu")
    name = torch.cuda.get_device_name(0) if args.device == "cuda" else "CPU dry run"
    work = Path(args.work or tempfile.mkdtemp(prefix="st3d_device_check_")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    print(f"scratch folder: {work}", flush=True)
    check_ops(device)
    setup: Dict[str, Any] = {}
    try:
        setup = tiny_setup(work)
    except Exception as exc:  # reported, and the checks that need the data are marked FAIL
        traceback.print_exc()
        RESULTS.append(("simulate the tiny kitti_like preset", "FAIL", 0.0, repr(exc)))
    if setup:
        check_pointpillars(device, setup)
        check_mimic(device, setup)
        if not args.skip_ld:
            check_tiny_ld(device, setup, work)
        check_pcdet(device, setup)
    print(f"\nSUMMARY ({time.perf_counter() - start:.0f} s, {name}):")
    for name, status, seconds, detail in RESULTS:
        print(f"  {status:4s}  {seconds:6.1f} s  {name}")
    failed = [r for r in RESULTS if r[1] == "FAIL"]
    print("RESULT:", "FAIL" if failed else "PASS")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
