"""Greedy rotated NMS on hand-built cases."""
from __future__ import annotations

import torch

from st3d_plugin.ops.nms import rotated_nms


def boxes(*xs, heading=0.0):
    return torch.tensor([[x, 0.0, 0.0, 2.0, 2.0, 2.0, heading] for x in xs], dtype=torch.float32)


def test_suppresses_overlapping_lower_scores():
    # 0 and 1 overlap with IoU 0.6 (x offset 0.5: intersection 3, union 5); 2 is far away
    kept = rotated_nms(boxes(0.0, 0.5, 10.0), torch.tensor([0.5, 0.9, 0.7]), 0.5)
    assert kept.tolist() == [1, 2]
    # above the overlap, both stay (suppression needs IoU > threshold)
    kept = rotated_nms(boxes(0.0, 0.5, 10.0), torch.tensor([0.5, 0.9, 0.7]), 0.6 + 1e-3)
    assert kept.tolist() == [1, 2, 0]


def test_chain_is_greedy_not_transitive():
    # 0-1 and 1-2 overlap (IoU 1/3 at offset 1), 0-2 only touch; 1 is dropped, 2 survives
    kept = rotated_nms(boxes(0.0, 1.0, 2.0), torch.tensor([0.9, 0.8, 0.7]), 0.3)
    assert kept.tolist() == [0, 2]


def test_pre_and_post_max_size():
    scores = torch.tensor([0.1, 0.4, 0.3, 0.2])
    far = boxes(0.0, 10.0, 20.0, 30.0)
    assert rotated_nms(far, scores, 0.1, pre_max_size=2).tolist() == [1, 2]
    assert rotated_nms(far, scores, 0.1, post_max_size=3).tolist() == [1, 2, 3]
    assert rotated_nms(far[:0], scores[:0], 0.1).tolist() == []


def test_rotation_is_taken_into_account():
    # the same centre, one turned 90 degrees: 4x1 bars cross with IoU 1/7
    bars = torch.tensor([[0, 0, 0, 4, 1, 1, 0.0], [0, 0, 0, 4, 1, 1, 1.5707963]])
    assert rotated_nms(bars, torch.tensor([0.9, 0.8]), 0.2).tolist() == [0, 1]
    assert rotated_nms(bars, torch.tensor([0.9, 0.8]), 0.1).tolist() == [0]


def _reference_nms(boxes_: torch.Tensor, scores: torch.Tensor, threshold: float) -> list:
    """Greedy NMS over the full IoU matrix, the textbook way."""
    from st3d_plugin.ops.iou import boxes_bev_iou

    iou = boxes_bev_iou(boxes_, boxes_)
    order = torch.argsort(scores, descending=True, stable=True).tolist()
    alive, keep = set(order), []
    for i in order:
        if i not in alive:
            continue
        keep.append(i)
        alive -= {j for j in order if j != i and iou[i, j] > threshold}
    return keep


def test_matches_full_matrix_greedy_nms_on_clustered_rotated_boxes():
    generator = torch.Generator().manual_seed(0)
    centres = torch.rand(12, 2, generator=generator) * 40
    count = 300
    pick = torch.randint(0, 12, (count,), generator=generator)
    boxes_ = torch.cat([centres[pick] + torch.randn(count, 2, generator=generator) * 0.8,
                        torch.zeros(count, 1),
                        3.5 + torch.rand(count, 1, generator=generator),
                        1.5 + torch.rand(count, 1, generator=generator) * 0.4,
                        torch.full((count, 1), 1.5),
                        torch.rand(count, 1, generator=generator) * 6.3], dim=1).double()
    scores = torch.rand(count, generator=generator)
    for threshold in (0.01, 0.1, 0.3, 0.7, 0.8):  # 0.01: ST3D's KITTI post-processing
        expected = _reference_nms(boxes_, scores, threshold)
        assert rotated_nms(boxes_, scores, threshold).tolist() == expected
        assert rotated_nms(boxes_, scores, threshold, post_max_size=5).tolist() == expected[:5]


def test_dense_low_threshold_nms_computes_few_exact_pairs(monkeypatch):
    """A weak detector's output: thousands of near but mostly disjoint boxes. The axis-aligned
    bound leaves the exact IoU for the pairs that can exceed the threshold."""
    import st3d_plugin.ops.nms as nms

    generator = torch.Generator().manual_seed(1)
    grid = torch.stack(torch.meshgrid(torch.arange(30.0), torch.arange(30.0), indexing="ij"),
                       -1).reshape(-1, 2) * 1.3  # an anchor-like lattice, 1.3 m apart
    count = len(grid)
    boxes_ = torch.cat([grid, torch.zeros(count, 1), torch.full((count, 1), 3.9),
                        torch.full((count, 1), 1.6), torch.full((count, 1), 1.5),
                        (torch.rand(count, 1, generator=generator) < 0.5) * 1.5707963],
                       dim=1).double()
    scores = torch.rand(count, generator=generator)
    pairs = []
    exact = nms.paired_boxes_bev_iou
    monkeypatch.setattr(nms, "paired_boxes_bev_iou", lambda a, b: pairs.append(len(a)) or exact(a, b))
    kept = rotated_nms(boxes_, scores, 0.01, post_max_size=500)
    assert kept.tolist() == _reference_nms(boxes_, scores, 0.01)[:500]
    assert sum(pairs) < 3000  # the circle test alone left 8385 pairs to compute exactly
