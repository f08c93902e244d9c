"""Inference over a loader, then the dataset's KITTI evaluation; detections and results on disk.

Writes ``final_result/data/<frame_id>.txt`` (KITTI detection files, one per frame),
``result.json`` (``results[class][metric][R11|R40][difficulty]``, AP in percent) and the table
``result.txt`` under the output folder, all atomically, logs the table as a result
(:mod:`st3d_plugin.engine.results_log`; the command line shows it) and returns the result dict.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Sequence

import torch
from tqdm import tqdm

from st3d_plugin.engine.device import batch_to_device
from st3d_plugin.engine.results_log import log_result
from st3d_plugin.eval.kitti import format_results
from st3d_plugin.fileio import atomic_write_text

LOGGER = logging.getLogger(__name__)


def _to_numpy(pred: Dict[str, Any]) -> Dict[str, Any]:
    return {key: value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value
            for key, value in pred.items()}


@torch.no_grad()
def predict(model: torch.nn.Module, loader: Iterable, device: torch.device,
            progress: bool = True) -> List[tuple]:
    """(frame_id, prediction dict of numpy arrays) per frame, in loader order."""
    model.eval()
    found: List[tuple] = []
    start = time.perf_counter()
    for batch in tqdm(loader, desc="inference", disable=not progress, dynamic_ncols=True,
                      leave=False):
        batch = model(batch_to_device(batch, device))
        for frame_id, pred in zip(batch["frame_id"], model.post_process(batch)):
            found.append((frame_id, _to_numpy(pred)))
    seconds = time.perf_counter() - start
    LOGGER.info("inference: %d frames in %.1f s (%.2f frames/s, loading included)", len(found),
                seconds, len(found) / max(seconds, 1e-9))
    return found


def evaluate(model: torch.nn.Module, loader: Iterable, dataset: Any, class_names: Sequence[str],
             output_dir: Path, device: torch.device, progress: bool = True) -> Dict[str, Any]:
    """Predict, convert to KITTI annotations, evaluate; writes detections and result.json."""
    output_dir = Path(output_dir)
    det_annos = [dataset.predictions_to_annotations(pred, frame_id)
                 for frame_id, pred in predict(model, loader, device, progress)]
    dataset.write_predictions(det_annos, output_dir / "final_result" / "data")
    results = dataset.evaluation(det_annos, list(class_names))
    table = format_results(results)
    atomic_write_text(output_dir / "result.json", json.dumps(results, indent=2, sort_keys=True))
    atomic_write_text(output_dir / "result.txt", table)
    log_result(table)
    LOGGER.info("evaluated %d frames; results in %s", len(det_annos), output_dir / "result.json")
    return results
