"""losses.silhouette on hand-made masks with IoUs known by hand."""

import numpy as np
import pytest
import torch
from PIL import Image

from drlab.losses.silhouette import (
    FACE_SEGMENTS,
    SEGMENT_COLOURS,
    fuzzy_iou_loss,
    hard_iou,
    mean_iou,
    soft_iou_loss,
    umi_map,
    write_umi_png,
)


def _squares():
    """Label 0: two 4x4 squares overlapping by half (inter 8, union 24 -> 1/3).
    Label 1: identical 2x2 squares (IoU 1). Label 2: disjoint (IoU 0). Label 3: both empty."""
    p = torch.zeros(4, 10, 10)
    t = torch.zeros(4, 10, 10)
    p[0, 0:4, 0:4] = 1
    t[0, 0:4, 2:6] = 1
    p[1, 6:8, 6:8] = 1
    t[1, 6:8, 6:8] = 1
    p[2, 8:10, 0:2] = 1
    t[2, 5:7, 0:2] = 1
    return p, t


def test_hard_iou_known_values():
    p, t = _squares()
    iou = hard_iou(p, t)
    assert iou.shape == (4,)
    assert torch.allclose(iou, torch.tensor([1 / 3, 1.0, 0.0, 1.0]))
    assert torch.isnan(hard_iou(p, t, empty=float("nan"))[3])
    # mean over the labels present (the empty one left out)
    assert torch.isclose(mean_iou(p, t), torch.tensor((1 / 3 + 1 + 0) / 3))
    # threshold: soft values just under 0.5 count as empty
    assert torch.allclose(hard_iou(0.49 * p, t), torch.tensor([0.0, 0.0, 0.0, 1.0]))


def test_hard_iou_leaves_out_the_invalid_pixels():
    """valid (H, W): pixels where it is 0 count in neither the intersection nor the union.
    Label 0 (p cols 0-3, t cols 2-5 of rows 0-3): with cols 0-1 left out, inter 8 / union 16."""
    p, t = _squares()
    valid = torch.ones(10, 10)
    valid[:, 0:2] = 0
    iou = hard_iou(p, t, valid=valid)
    assert torch.allclose(iou, torch.tensor([0.5, 1.0, 1.0, 1.0]))  # label 2 (cols 0-1) now empty
    assert torch.isnan(hard_iou(p, t, valid=valid, empty=float("nan"))[2])
    assert torch.isclose(mean_iou(p, t, valid=valid), torch.tensor((0.5 + 1.0) / 2))
    assert torch.equal(hard_iou(p, t, valid=torch.ones(10, 10)), hard_iou(p, t))


def test_hard_iou_batched():
    p, t = _squares()
    pb = torch.stack([p, t])  # image 2: perfect agreement
    tb = torch.stack([t, t])
    per = hard_iou(pb, tb, per_image=True)
    assert per.shape == (2, 4)
    assert torch.allclose(per[1], torch.ones(4))
    # pooled over the batch: label 0 inter 8+16, union 24+16
    assert torch.isclose(hard_iou(pb, tb)[0], torch.tensor(24 / 40))


def test_all_empty():
    z = torch.zeros(6, 5, 5)
    assert torch.allclose(hard_iou(z, z), torch.ones(6))
    assert float(mean_iou(z, z)) == 1.0
    zr = z.clone().requires_grad_()
    loss = soft_iou_loss(zr, z)
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(zr.grad).all()


def test_soft_iou_values_and_reduction():
    p, t = _squares()
    per = soft_iou_loss(p, t, reduction="none")
    assert torch.allclose(per, torch.tensor([1 - 1 / 3, 0.0, 1.0, 0.0]), atol=1e-5)
    assert torch.isclose(soft_iou_loss(p, t), per.mean())
    assert torch.isclose(soft_iou_loss(p, t, reduction="sum"), per.sum())
    x = torch.full((1, 2, 2), 0.5)
    y = torch.ones(1, 2, 2)
    # sum xy = 2, sum(x + y - xy) = 4 -> loss 0.5
    assert torch.isclose(soft_iou_loss(x, y), torch.tensor(0.5), atol=1e-6)
    assert soft_iou_loss(
        torch.stack([p, t]), torch.stack([t, t]), reduction="none_per_image"
    ).shape == (2, 4)
    with pytest.raises(ValueError):
        soft_iou_loss(p, t, reduction="bogus")


def test_soft_iou_gradient_finite_differences():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 6, 7, generator=g, dtype=torch.float64).requires_grad_()
    y = (torch.rand(3, 6, 7, generator=g, dtype=torch.float64) > 0.5).double()
    assert torch.autograd.gradcheck(lambda a: soft_iou_loss(a, y), (x,))
    assert torch.autograd.gradcheck(lambda a: soft_iou_loss(a, y, reduction="none"), (x,))


def test_fuzzy_iou_is_the_iou_on_hard_masks_and_unbiased_on_soft_ones():
    p, t = _squares()
    assert torch.allclose(fuzzy_iou_loss(p, t, reduction="none"), 1 - hard_iou(p, t), atol=1e-5)
    # a blurred disc as target: the fuzzy loss is minimal (0) at the target itself, while the
    # product soft IoU prefers a dilated prediction (the bias that pulls fits off the truth)
    yy, xx = torch.meshgrid(torch.arange(40.0), torch.arange(40.0), indexing="ij")
    r = ((yy - 19.5) ** 2 + (xx - 19.5) ** 2).sqrt()

    def disc(radius):
        return torch.sigmoid((radius - r) / 1.5)[None]

    target = disc(8.0)
    radii = [7.0, 8.0, 9.0, 10.0]
    fz = [float(fuzzy_iou_loss(disc(a), target)) for a in radii]
    sf = [float(soft_iou_loss(disc(a), target)) for a in radii]
    assert fz[1] < 1e-6 and min(fz) == fz[1]
    assert sf[2] < sf[1]  # soft IoU: the dilated disc scores better than the truth
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 5, 6, generator=g, dtype=torch.float64).requires_grad_()
    y = torch.rand(2, 5, 6, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: fuzzy_iou_loss(a, y), (x,))
    z = torch.zeros(6, 5, 5, requires_grad=True)
    loss = fuzzy_iou_loss(z, torch.zeros(6, 5, 5))
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(z.grad).all()


def test_umi_colours():
    p, t = _squares()
    names = ["nose", "eyes", "eyebrows", "lower_lip"]
    img = umi_map(p, t, names)
    assert img.shape == (10, 10, 3) and img.dtype == np.uint8
    nose = np.array(SEGMENT_COLOURS["nose"])
    assert (img[1, 0] == nose).all() and (img[1, 5] == nose).all()  # pred-only / target-only
    assert (img[1, 3] == 0).all()  # intersection
    assert (img[6, 6] == 0).all()  # label 1 agrees
    assert (img[9, 0] == np.array(SEGMENT_COLOURS["eyebrows"])).all()
    assert (img[5, 0] == np.array(SEGMENT_COLOURS["eyebrows"])).all()
    assert (img[9, 9] == 0).all()
    # skin is painted below the parts
    ps = torch.zeros(2, 4, 4)
    ts = torch.zeros(2, 4, 4)
    ps[:, 0, 0] = 1
    img = umi_map(ps, ts, ["eyes", "skin"])
    assert (img[0, 0] == np.array(SEGMENT_COLOURS["eyes"])).all()


def test_write_umi_png(tmp_path):
    p = torch.zeros(6, 64, 64)
    t = torch.zeros(6, 64, 64)
    p[5, 8:56, 8:56] = 1
    t[5, 8:56, 12:60] = 1
    p[2, 20:30, 28:36] = 1
    t[2, 22:32, 28:36] = 1
    out = tmp_path / "umi.png"
    miou = write_umi_png(out, p, t, FACE_SEGMENTS, scale=2)
    im = np.asarray(Image.open(out))
    assert im.shape == (128, 128, 3)
    expect = (48 * 44 / (48 * 52) + 8 * 8 / (12 * 8)) / 2
    assert abs(miou - expect) < 1e-6
    # text was drawn: bright grey (anti-aliased white) pixels near the bottom-left, where the
    # UMI itself is black
    blank = umi_map(p, t, FACE_SEGMENTS).repeat(2, 0).repeat(2, 1)
    assert (blank[-14:, :60] == 0).all()
    grey = (im[-14:, :60].min(-1) > 150) & (np.ptp(im[-14:, :60].astype(int), axis=-1) < 8)
    assert grey.sum() > 20
