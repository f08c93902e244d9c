"""Batch dicts onto a device: the one rule the loop, inference and the hooks share."""
from __future__ import annotations

from typing import Any, Dict

import torch


def batch_to_device(batch: Dict[str, Any], device: torch.device) -> Dict[str, Any]:
    """Tensors of the batch dict onto ``device``; other entries (frame ids, records) as they are."""
    return {key: value.to(device, non_blocking=True) if isinstance(value, torch.Tensor) else value
            for key, value in batch.items()}
