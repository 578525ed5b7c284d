"""ProbIoU, the simplified task-aligned assigner and the OBB loss of tools/loss.py."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # the CI box and this one are small and shared; 1 thread is fastest there

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

from loss import OBBLoss, probiou  # noqa: E402
from rbyolo import ModelSpec, OBBModel, make_anchors  # noqa: E402


def test_probiou_is_one_for_equal_boxes_and_equivalent_forms_and_falls_with_offset() -> None:
    b = torch.tensor([[50.0, 40.0, 30.0, 3.0, 0.3]])
    assert probiou(b, b).item() == pytest.approx(1.0, abs=1e-3)
    swapped = torch.tensor([[50.0, 40.0, 3.0, 30.0, 0.3 + math.pi / 2]])
    assert probiou(b, swapped).item() == pytest.approx(1.0, abs=1e-3)
    turned = torch.tensor([[50.0, 40.0, 30.0, 3.0, 0.3 + math.pi]])
    assert probiou(b, turned).item() == pytest.approx(1.0, abs=1e-3)
    near = probiou(b, b + torch.tensor([[0.0, 0.5, 0, 0, 0]])).item()
    far = probiou(b, b + torch.tensor([[0.0, 3.0, 0, 0, 0]])).item()
    assert 1.0 > near > far > 0.0


def test_a_thin_box_between_anchor_rows_still_gets_positive_anchors() -> None:
    torch.manual_seed(0)
    model = OBBModel(ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32))
    crit = OBBLoss(model)
    anchors, strides = make_anchors([(16, 16), (8, 8), (4, 4)], (8, 16, 32))
    n = anchors.shape[0]
    # 2 px wide, horizontal, at y = 48: the anchor rows are at y = 44 and 52 (stride 8), none inside the box
    gt = torch.tensor([[64.0, 48.0, 40.0, 2.0, 0.0]])
    pred = torch.tensor([[64.0, 48.0, 40.0, 2.0, 0.0]]).repeat(n, 1)
    fg, idx, score = crit.assign(pred, torch.full((n,), 0.5), gt, anchors * strides, strides)
    assert fg.sum().item() >= 1
    assert (idx[fg] == 0).all() and (score[fg] > 0).all()
    ys, st = (anchors * strides)[fg, 1], strides[fg, 0]
    assert ((ys - 48).abs() <= 1 + st / 2 + 1e-6).all()  # only anchors within half their stride of the box
    assert (st == 8).any()


def test_the_loss_is_finite_and_its_gradient_reaches_every_head_branch() -> None:
    torch.manual_seed(0)
    model = OBBModel(ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32)).train()
    crit = OBBLoss(model)
    x = torch.rand(2, 3, 128, 128)
    targets = [torch.tensor([[60.0, 64.0, 50.0, 6.0, 0.4]]), torch.zeros((0, 5))]
    loss, parts = crit(model(x), targets)
    assert torch.isfinite(loss) and all(math.isfinite(v) for v in parts.values())
    loss.backward()
    for branch in (model.head.cv2, model.head.cv3, model.head.cv4):
        g = branch[0][-1].weight.grad
        assert g is not None and g.abs().sum().item() > 0
