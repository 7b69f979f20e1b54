"""The generic losses refuse inputs they would misread and let a NaN show (probe 47 of stop 44):
torch's broadcasting and a `where` over NaN had turned each of these into a plausible number."""

import re

import pytest
import torch

from drlab.losses.mesh import mean_vertex_distance, vertex_mse
from drlab.losses.silhouette import fuzzy_iou_loss, hard_iou, mean_iou, soft_iou_loss
from drlab.losses.texture import as_grey, shading_mse, texture_loss


def _masks():
    p = torch.zeros(2, 8, 8)
    t = torch.zeros(2, 8, 8)
    p[:, 2:6, 2:6] = 1
    t[:, 3:7, 3:7] = 1
    return p, t


@pytest.mark.parametrize("loss", [soft_iou_loss, fuzzy_iou_loss])
def test_a_nan_pixel_makes_the_iou_loss_nan_not_perfect(loss):
    p, t = _masks()
    clean = loss(p, t, reduction="none")
    assert float(clean[0]) == pytest.approx(1 - 9 / 23, abs=1e-5)
    p[0, 0, 0] = float("nan")
    per_label = loss(p, t, reduction="none")
    assert torch.isnan(per_label[0]) and float(per_label[1]) == pytest.approx(float(clean[1]))
    assert torch.isnan(loss(p, t))  # the run's finiteness check sees it
    # labels empty in both masks still score 0
    z = torch.zeros(1, 4, 4)
    assert float(loss(z, z)) == 0.0


def test_hard_iou_of_nan_masks_is_nan():
    p, t = _masks()
    p[1] = float("nan")
    iou = hard_iou(p, t)
    assert float(iou[0]) == pytest.approx(9 / 23) and torch.isnan(iou[1])
    assert torch.isnan(hard_iou(p[None], t[None], per_image=True)[0, 1])
    # the mean too (it left the NaN label out as if empty: an all-NaN pred scored 1.0)
    assert torch.isnan(mean_iou(p, t)) and torch.isnan(
        mean_iou(torch.full_like(p, float("nan")), t)
    )
    p[1] = 0.0  # a label empty in both is still left out
    t[1] = 0.0
    assert float(mean_iou(p, t)) == pytest.approx(9 / 23)


@pytest.mark.parametrize("scale, words", [(255.0, "divide it by 255"), (-1.0, "got [-1")])
def test_masks_outside_0_1_are_refused(scale, words):
    """A 0 / 255 target (a PNG read as it is) gave soft IoU loss -254 for a perfect match and
    fuzzy 0.996; a negative pred a loss above 1."""
    p, t = _masks()
    for loss in (soft_iou_loss, fuzzy_iou_loss):
        with pytest.raises(ValueError, match=re.escape(words)):
            loss(p, t * scale if scale > 0 else t) if scale > 0 else loss(p * scale, t)
    assert float(soft_iou_loss(t, t)) == pytest.approx(0.0, abs=1e-5)  # [0, 1]: fine


def test_a_renders_h_w_1_mask_is_refused_and_bool_masks_are_read_as_0_1():
    p, t = _masks()
    hw1 = p[0][..., None]
    with pytest.raises(ValueError, match=r"look like a render's \(H, W, 1\) image"):
        soft_iou_loss(hw1, t[0][..., None])
    assert float(soft_iou_loss(p.bool(), t.bool())) == pytest.approx(float(soft_iou_loss(p, t)))


def test_vertex_losses_refuse_shapes_that_only_broadcast():
    a = torch.rand(100, 3)
    for b in (torch.rand(1, 3), torch.rand(100, 1), torch.rand(5, 100, 3)):
        with pytest.raises(ValueError, match="vertex sets of shapes"):
            vertex_mse(a, b)
        with pytest.raises(ValueError, match="vertex sets of shapes"):
            mean_vertex_distance(a, b)
    batch = torch.rand(4, 100, 3)  # a batch against one target set stays allowed
    assert float(vertex_mse(batch, a)) == pytest.approx(float(((batch - a) ** 2).sum(-1).mean()))


def test_image_losses_refuse_mismatched_or_channels_first_images():
    x = torch.rand(16, 16, 3)
    with pytest.raises(ValueError, match="images of shapes"):
        shading_mse(x, x[..., :1])
    with pytest.raises(ValueError, match="images of shapes"):
        shading_mse.prepare(x)(x[:1])
    with pytest.raises(ValueError, match="a 3-D image is"):
        as_grey(torch.rand(3, 16, 16))
    assert texture_loss(x, x) == pytest.approx(0.0, abs=1e-6)
    assert as_grey(x.permute(2, 0, 1)[None]).shape == (1, 1, 16, 16)


def test_a_per_image_valid_region_is_per_image():
    """valid (B, H, W) for masks (B, L, H, W) with B = L: image b's region was applied to
    label b (broadcast); a valid that fits nothing was a raw torch error."""
    p = torch.zeros(2, 2, 4, 4)
    p[:, :, :2] = 1.0  # both images, both labels: the top half
    valid = torch.zeros(2, 4, 4)
    valid[0, :2] = 1.0  # image 0: only the top half counts; image 1: only the bottom
    valid[1, 2:] = 1.0
    t = p.clone()
    t[1] = 0.0  # image 1's target is empty: its (bottom) valid region holds no pixel of either
    iou = hard_iou(p, t, per_image=True, valid=valid)
    assert iou.tolist() == [[1.0, 1.0], [1.0, 1.0]]  # image 1: empty in both where valid
    with pytest.raises(ValueError, match=re.escape("valid (3, 4) does not fit masks (2, 2, 4, 4)")):
        hard_iou(p, t, valid=torch.ones(3, 4))
