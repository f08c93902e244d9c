"""Anchor target assignment on hand-made anchors and boxes (rotated BEV IoU, OpenPCDet rules)."""
from __future__ import annotations

import torch

from st3d_plugin.models.target_assigner import AnchorTargetAssigner
from st3d_plugin.ops.box_coder import ResidualCoder

# Four 4 x 2 m car anchors, heading 0, against a box at (10, 0) of the same size: IoU 1, 0.538,
# 0.778 and 0 (thresholds 0.6 / 0.45).
ANCHORS = torch.tensor([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],   # on the box
                        [10.0, 0.6, 0.0, 4.0, 2.0, 1.5, 0.0],   # IoU 5.6/10.4 = 0.538: in between
                        [10.5, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],   # IoU 7/9 = 0.778
                        [40.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])  # far


def assigner(anchors=ANCHORS, classes=None):
    n = len(anchors)
    classes = torch.ones(n, dtype=torch.long) if classes is None else classes
    return AnchorTargetAssigner(anchors, classes, torch.full((n,), 0.6), torch.full((n,), 0.45),
                                ResidualCoder())


def box(x, y, cls, heading=0.0, dx=4.0, dy=2.0):
    return [x, y, 0.0, dx, dy, 1.5, heading, cls]


def test_positive_negative_and_in_between():
    out = assigner().assign(torch.tensor([[box(10.0, 0.0, 1)]]))
    assert out["box_cls_labels"].tolist() == [[1, -1, 1, 0]]
    # in-between anchors keep their gt too (the IoU branch learns on them)
    assert out["box_gt_index"].tolist() == [[0, 0, 0, -1]]
    targets = out["box_reg_targets"][0]
    assert torch.allclose(targets[0], torch.zeros(7), atol=1e-6)  # the anchor is the box
    diagonal = (4.0 ** 2 + 2.0 ** 2) ** 0.5
    assert torch.allclose(targets[2, 0], torch.tensor(-0.5 / diagonal))
    assert torch.all(targets[[1, 3]] == 0)


def test_best_anchor_is_forced_positive_below_threshold():
    # A box rotated 90 degrees sits across the anchors: IoU with anchor 0 is 4/(8+8-4) = 1/3 < 0.45.
    out = assigner().assign(torch.tensor([[box(10.0, 0.0, 1, heading=1.5707963)]]))
    labels = out["box_cls_labels"][0].tolist()
    assert labels[0] == 1 and labels[3] == 0
    assert out["box_gt_index"][0, 0] == 0


def test_ignore_region_gets_no_cls_and_no_box_loss():
    out = assigner().assign(torch.tensor([[box(10.0, 0.0, -1)]]))
    assert out["box_cls_labels"].tolist() == [[-1, -1, -1, 0]]
    assert out["box_gt_index"].tolist() == [[-1, -1, -1, -1]]
    assert torch.all(out["box_reg_targets"] == 0)


def test_ignore_region_does_not_mask_a_real_box_elsewhere():
    gt = torch.tensor([[box(10.0, 0.0, 1), box(40.0, 0.0, -1)]])
    out = assigner().assign(gt)
    assert out["box_cls_labels"].tolist() == [[1, -1, 1, -1]]


def test_padding_rows_take_no_part():
    padded = torch.tensor([[box(10.0, 0.0, 1), [0.0] * 8, [0.0] * 8], [[0.0] * 8] * 3])
    out = assigner().assign(padded)
    assert out["box_cls_labels"].tolist() == [[1, -1, 1, 0], [0, 0, 0, 0]]
    assert out["box_gt_index"][1].tolist() == [-1, -1, -1, -1]


def test_anchors_only_match_boxes_of_their_class():
    classes = torch.tensor([1, 1, 2, 2])
    out = assigner(classes=classes).assign(torch.tensor([[box(10.0, 0.0, 2)]]))
    # anchors 0, 1 are class 1 (no class-1 box: background); anchor 2 is class 2 and overlaps 0.778
    assert out["box_cls_labels"].tolist() == [[0, 0, 2, 0]]


def test_each_frame_matches_its_own_boxes():
    gt = torch.tensor([[box(40.0, 0.0, 1)], [box(10.0, 0.0, 1)]])
    labels = assigner().assign(gt)["box_cls_labels"].tolist()
    assert labels == [[0, 0, 0, 1], [1, -1, 1, 0]]


def _dense_reference(assigner_: AnchorTargetAssigner, gt_boxes: torch.Tensor) -> dict:
    """The assignment over the full (frame, anchor, box) IoU tensor, the textbook way."""
    from st3d_plugin.models.target_assigner import IGNORE, aligned_extents

    batch, boxes_per_frame = gt_boxes.shape[:2]
    classes = gt_boxes[..., 7].round().long()
    a_low, a_high = aligned_extents(assigner_.anchors)
    b_low, b_high = aligned_extents(gt_boxes[..., :7].reshape(-1, 7))
    extent = (torch.minimum(a_high[:, None], b_high[None]) -
              torch.maximum(a_low[:, None], b_low[None])).clamp(min=0)
    inter = extent.prod(-1)
    union = (a_high - a_low).prod(-1)[:, None] + (b_high - b_low).prod(-1)[None] - inter
    iou_all = torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))
    iou_all = iou_all.view(-1, batch, boxes_per_frame).permute(1, 0, 2)  # (B, N, M)
    labels = torch.zeros(batch, len(assigner_.anchors), dtype=torch.long)
    index = torch.full_like(labels, -1)
    for cls in torch.unique(classes.abs()[classes != 0]).tolist():
        anchor_idx = torch.nonzero(assigner_.anchor_classes == cls, as_tuple=True)[0]
        iou = iou_all[:, anchor_idx] * (classes.abs() == cls)[:, None, :]
        best_iou, best_box = iou.max(dim=2)
        cls_labels = torch.full_like(best_box, IGNORE)
        cls_labels[best_iou < assigner_.unmatched_threshold[anchor_idx]] = 0
        cls_labels[best_iou >= assigner_.matched_threshold[anchor_idx]] = cls
        in_band = best_iou >= assigner_.unmatched_threshold[anchor_idx]
        box_best = iou.max(dim=1, keepdim=True).values
        f, a, m = torch.nonzero((iou == box_best) & (box_best > 0), as_tuple=True)
        best_box[f, a] = m
        cls_labels[f, a] = cls
        in_band[f, a] = True
        ignore = torch.gather(classes, 1, best_box) < 0
        cls_labels[ignore & ((best_iou > 0) | in_band)] = IGNORE
        labels[:, anchor_idx] = cls_labels
        index[:, anchor_idx] = torch.where(in_band & ~ignore, best_box, torch.full_like(best_box, -1))
    return {"box_cls_labels": labels, "box_gt_index": index}


def test_sparse_pairs_give_the_dense_assignment():
    """Random scenes on an anchor lattice of two classes, with ignore regions, turned boxes and
    padding: the assignment from overlapping pairs only equals the dense one."""
    from st3d_plugin.models.anchors import AnchorGenerator

    configs = [{"class_name": name, "anchor_sizes": [size], "anchor_rotations": [0, 1.57],
                "anchor_bottom_heights": [-1.7], "feature_map_stride": 2,
                "matched_threshold": m, "unmatched_threshold": u}
               for name, size, m, u in (("Car", [3.9, 1.6, 1.5], 0.6, 0.45),
                                        ("Cyclist", [1.8, 0.6, 1.7], 0.5, 0.35))]
    table = AnchorGenerator([0, -16, -3, 32, 16, 1], configs, ["Car", "Cyclist"]).generate((40, 40))
    assigner_ = AnchorTargetAssigner(table["anchors"], table["classes"],
                                     table["matched_threshold"], table["unmatched_threshold"],
                                     ResidualCoder())
    generator = torch.Generator().manual_seed(7)
    for trial in range(6):
        count = 12
        boxes = torch.zeros(3, count, 8)
        boxes[..., 0] = torch.rand(3, count, generator=generator) * 34 - 1
        boxes[..., 1] = torch.rand(3, count, generator=generator) * 34 - 17
        boxes[..., 3] = 1.5 + torch.rand(3, count, generator=generator) * 3
        boxes[..., 4] = 0.6 + torch.rand(3, count, generator=generator) * 1.4
        boxes[..., 5] = 1.5
        boxes[..., 6] = (torch.rand(3, count, generator=generator) - 0.5) * 7
        boxes[..., 7] = torch.randint(1, 3, (3, count), generator=generator).float()
        boxes[:, ::4, 7] *= -1  # ignore regions
        boxes[1, 8:] = 0  # padding rows
        boxes[2] = 0 if trial == 5 else boxes[2]  # a frame without boxes
        if trial == 4:
            boxes[0, 1, :7] = boxes[0, 0, :7]  # a duplicate box: ties
        out = assigner_.assign(boxes)
        expected = _dense_reference(assigner_, boxes)
        assert torch.equal(out["box_cls_labels"], expected["box_cls_labels"]), trial
        assert torch.equal(out["box_gt_index"], expected["box_gt_index"]), trial
