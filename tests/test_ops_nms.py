"""Greedy rotated NMS on hand-built cases, and against greedy NMS over the full IoU matrix."""
from __future__ import annotations

import math

import pytest
import torch

from st3d_plugin.ops.iou import boxes_bev_iou
from st3d_plugin.ops.nms import _top_order, batched_rotated_nms, rotated_nms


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
    monkeypatch.setattr(nms, "paired_boxes_bev_iou",
                        lambda a, b: pairs.append(len(a)) or exact(a, b))
    kept = rotated_nms(boxes_, scores, 0.01, post_max_size=500)
    assert kept.tolist() == _reference_nms(boxes_, scores, 0.01)[:500]
    assert sum(pairs) < 3000  # the circle test alone left 8385 pairs to compute exactly


def _matrix_nms(iou: torch.Tensor, scores: torch.Tensor, threshold: float,
                pre: int = None, post: int = None) -> list:
    """Greedy NMS over a precomputed full IoU matrix (the reference, fast enough for seeds)."""
    order = torch.argsort(scores, descending=True, stable=True)[:pre].tolist()
    over = (iou > threshold).numpy()
    alive = {i: True for i in order}
    keep = []
    for i in order:
        if not alive[i]:
            continue
        keep.append(i)
        for j in order:
            if alive[j] and j != i and over[i, j]:
                alive[j] = False
    return keep[:post]


def _scene(seed: int, count: int = 160) -> tuple:
    """Detector-like output: clusters of near-duplicates around a few cars (jitters down to
    1e-4 m and rad), headings anywhere incl. half turns, boxes shifted to an IoU near 0.8, tied
    scores; float64."""
    generator = torch.Generator().manual_seed(seed)
    cars = torch.rand(6, 2, generator=generator, dtype=torch.float64) * 30
    heading = (torch.rand(6, generator=generator, dtype=torch.float64) - 0.5) * 2 * math.pi
    pick = torch.randint(0, 6, (count,), generator=generator)
    scale = 10.0 ** -torch.randint(0, 5, (count, 1), generator=generator).double()
    xy = cars[pick] + torch.randn(count, 2, generator=generator, dtype=torch.float64) * scale
    turn = heading[pick] + torch.randn(count, generator=generator, dtype=torch.float64) * \
        scale[:, 0] * 0.3 + math.pi * torch.randint(0, 2, (count,), generator=generator)
    size = torch.tensor([3.9, 1.6, 1.5], dtype=torch.float64) * \
        (1 + 0.05 * torch.randn(count, 3, generator=generator, dtype=torch.float64) * scale)
    boxes_ = torch.cat([xy, torch.zeros(count, 1, dtype=torch.float64), size, turn[:, None]], 1)
    # a shift of a ninth of the length along the heading: IoU (L - d) / (L + d) = 0.8
    shifted = boxes_[:20].clone()
    shift = shifted[:, 3] / 9 * (1 + 1e-6 * torch.randn(20, generator=generator,
                                                         dtype=torch.float64))
    shifted[:, 0] += shift * torch.cos(shifted[:, 6])
    shifted[:, 1] += shift * torch.sin(shifted[:, 6])
    boxes_ = torch.cat([boxes_, shifted])
    scores = torch.randint(0, 40, (len(boxes_),), generator=generator).double() / 40  # ties
    return boxes_, scores


@pytest.mark.parametrize("seed", range(12))
def test_equals_full_matrix_greedy_on_random_scenes(seed):
    boxes_, scores = _scene(seed)
    if seed % 2:
        boxes_, scores = boxes_.float(), scores.float()
    iou = boxes_bev_iou(boxes_, boxes_)
    for threshold in (0.01, 0.3, 0.8, 0.95):
        for pre, post in ((None, None), (120, 30), (None, 7)):
            expected = _matrix_nms(iou, scores, threshold, pre, post)
            got = rotated_nms(boxes_, scores, threshold, pre_max_size=pre, post_max_size=post)
            assert got.tolist() == expected, (threshold, pre, post)


def test_small_blocks_split_rounds_and_long_chains_give_the_same_result(monkeypatch):
    """Every path of the block loop: many blocks, rounds split for too many pairs, chains
    settled one by one after the fixed-point rounds, every pair decided by the exact IoU."""
    import st3d_plugin.ops.nms as nms

    cases = [_scene(seed) for seed in (20, 21, 22)]
    expected = [[_matrix_nms(boxes_bev_iou(b, b), s, t) for t in (0.01, 0.8)] for b, s in cases]
    for block, slack, max_pairs, rounds in ((16, 1e-3, 1 << 22, 64), (2048, 1.0, 300, 1),
                                            (7, 1e-3, 50, 2)):
        monkeypatch.setattr(nms, "_BLOCK", block)
        monkeypatch.setattr(nms, "_BOUND_SLACK", slack)
        monkeypatch.setattr(nms, "_MAX_PAIRS", max_pairs)
        monkeypatch.setattr(nms, "_FIXED_POINT_ROUNDS", rounds)
        for (boxes_, scores), wanted in zip(cases, expected):
            for threshold, keep in zip((0.01, 0.8), wanted):
                assert rotated_nms(boxes_, scores, threshold).tolist() == keep


def test_batched_frames_equal_one_frame_at_a_time():
    frames = [_scene(seed) for seed in (30, 31, 32)]
    frames.append((frames[0][0][:0], frames[0][1][:0]))  # a frame without boxes
    boxes_list, scores_list = zip(*frames)
    for pre, post in ((None, None), (100, 12)):
        batched = batched_rotated_nms(boxes_list, scores_list, 0.8, pre, post)
        single = [rotated_nms(b, s, 0.8, pre, post) for b, s in frames]
        assert [k.tolist() for k in batched] == [k.tolist() for k in single]
    # a (B, N, 7) tensor, frames laid over one another, as the ROI sampler passes them
    stacked = torch.stack([frames[0][0], frames[0][0] + 0.01, frames[0][0]])
    scores = torch.stack([frames[0][1]] * 3)
    kept = batched_rotated_nms(stacked, scores, 0.8, None, 50)
    assert kept[0].tolist() == kept[2].tolist() == rotated_nms(frames[0][0], frames[0][1], 0.8,
                                                               None, 50).tolist()


@pytest.mark.parametrize("count", [1, 5, 37, 768, 999, 1000, 1200])
def test_top_order_is_the_stable_sorts_prefix(count):
    """The partial sort gives the first ``count`` ranks of the full stable descending sort:
    with many ties (scores on a coarse grid, so the cut falls inside a tie), with -inf and NaN
    (the full sort decides, as before), and when ``count`` covers every score."""
    gen = torch.Generator().manual_seed(count)
    tied = torch.randint(0, 40, (1000,), generator=gen).float() / 40
    spread = torch.rand(1000, generator=gen)
    odd = spread.clone()
    odd[::7], odd[3::11] = float("nan"), float("-inf")
    for scores in (tied, spread, odd):
        full = torch.argsort(scores, descending=True, stable=True)
        assert torch.equal(_top_order(scores, count), full[:count])
