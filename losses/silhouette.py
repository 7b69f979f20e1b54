"""Segment-silhouette metrics and losses (NEO-3DF supplementary, Fig. 3).

Masks are per label: ``(L, H, W)`` or batched ``(B, L, H, W)``; values in [0, 1] (soft) or
{0, 1} (hard). Label order follows ``label_names`` (default :data:`FACE_SEGMENTS`).

* :func:`hard_iou`      -- thresholded IoU per label, ``(L,)`` (batch pooled) or ``(B, L)``.
* :func:`mean_iou`      -- mean over labels of :func:`hard_iou` (labels empty in both ignored).
* :func:`soft_iou_loss` -- ``1 - sum(x y) / sum(x + y - x y)`` per label, differentiable (the
  seed's definition; for soft masks its minimum is NOT at x = y: it prefers a dilated x).
* :func:`fuzzy_iou_loss` -- ``1 - sum(min(x, y)) / sum(max(x, y))`` per label (the fuzzy-set
  Jaccard index): 0 exactly when x = y, so fitting blurred masks is unbiased.
* :func:`umi_map`       -- union-minus-intersection image (uint8 ``H x W x 3``).
* :func:`umi_image`     -- the UMI image with the IoU printed on it (uint8 sRGB), NEO-3DF Fig. 3.
* :func:`write_umi_png` -- :func:`umi_image` as a PNG (atomic).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from drlab.framework.lab.registry import register_loss

__all__ = [
    "FACE_SEGMENTS",
    "SEGMENT_COLOURS",
    "hard_iou",
    "mean_iou",
    "soft_iou_loss",
    "fuzzy_iou_loss",
    "umi_map",
    "umi_image",
    "write_umi_png",
]

FACE_SEGMENTS = ("eyebrows", "eyes", "nose", "upper_lip", "lower_lip", "skin")

#: one sRGB uint8 colour per segment name (used by :func:`umi_map`)
SEGMENT_COLOURS = {
    "eyebrows": (230, 159, 0),
    "eyes": (86, 180, 233),
    "nose": (0, 158, 115),
    "upper_lip": (213, 94, 0),
    "lower_lip": (204, 121, 167),
    "skin": (240, 228, 66),
}
_FALLBACK = [(0, 114, 178), (255, 0, 0), (0, 255, 0), (255, 0, 255), (0, 255, 255), (128, 128, 128)]


def _check(pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    if pred.ndim not in (3, 4):
        raise ValueError(f"masks must be (L,H,W) or (B,L,H,W), got {tuple(pred.shape)}")
    if pred.ndim == 3 and pred.shape[-1] == 1 and pred.shape[0] > 1:
        # a renderer's (H, W, 1) mask read as H labels of (W, 1) pixels scored per row
        raise ValueError(
            f"masks of shape {tuple(pred.shape)} look like a render's (H, W, 1) image; masks "
            "are (L, H, W): pass mask.permute(2, 0, 1) (segments (H, W, L) the same way)"
        )


def _as_float(pred: torch.Tensor, target: torch.Tensor) -> tuple:
    """The masks as floating point (bool masks are 0 / 1), after `_check`; a `ValueError`
    for values outside [0, 1] (a 0 / 255 mask read from a PNG gave a loss of -254 for a
    perfect match; NaN passes, for the run's finite checks to see)."""
    _check(pred, target)
    f = lambda x: x if x.is_floating_point() else x.float()  # noqa: E731
    pred, target = f(pred), f(target)
    for name, x in (("pred", pred), ("target", target)):
        with torch.no_grad():
            lo, hi = (
                float(torch.nan_to_num(x, nan=0.0).min()),
                float(torch.nan_to_num(x, nan=0.0).max()),
            )
        if lo < -MASK_SLACK or hi > 1 + MASK_SLACK:
            hint = " (a 0 / 255 mask? divide it by 255)" if hi > 1.5 else ""
            raise ValueError(
                f"{name}: mask values must lie in [0, 1], got [{lo:.4g}, {hi:.4g}]{hint}"
            )
    return pred, target


#: how far outside [0, 1] a soft mask may stray (float rounding of a render's coverage)
MASK_SLACK = 1e-4


def hard_iou(
    pred: torch.Tensor,
    target: torch.Tensor,
    threshold: float = 0.5,
    per_image: bool = False,
    empty: float = 1.0,
    valid: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Per-label IoU of ``pred > threshold`` vs ``target > threshold``.

    pred, target: (L,H,W) or (B,L,H,W). Returns (L,): intersection and union summed over the
    batch and the pixels; with ``per_image=True`` and a batch, (B,L). A label empty in both
    masks gets ``empty`` (default 1: perfect agreement; pass ``float('nan')`` to mark it); a
    label with a NaN pixel in either mask gets NaN.
    valid: (H,W) (or broadcastable to pred), pixels where it is <= 0.5 are left out of both
    the intersection and the union (an ignored class of the target); None: every pixel.
    Not differentiable (use :func:`soft_iou_loss`)."""
    _check(pred, target)
    p = pred > threshold
    t = target > threshold
    nan = torch.isnan(pred) | torch.isnan(target)  # (a NaN compares as background)
    if valid is not None:
        keep = _valid_mask(valid, p.shape)
        p, t, nan = p & keep, t & keep, nan & keep
    dims = (-2, -1) if (per_image or p.ndim == 3) else (0, -2, -1)
    inter = (p & t).sum(dim=dims).double()
    union = (p | t).sum(dim=dims).double()
    iou = inter / union.clamp_min(1)
    iou = torch.where(union > 0, iou, torch.full_like(iou, empty))
    return torch.where(nan.any(dim=dims), torch.full_like(iou, float("nan")), iou).float()


def _valid_mask(valid: torch.Tensor, shape: tuple) -> torch.Tensor:
    """`valid > 0.5` laid out for masks of `shape` (L, H, W) or (B, L, H, W): (H, W) for every
    image and label, (B, H, W) per image of a batch (broadcast as it is, it was matched to the
    labels when B = L), or broadcastable to `shape`; a ValueError naming both shapes else."""
    v = torch.as_tensor(valid)
    if v.ndim == 3 and len(shape) == 4 and v.shape == (shape[0], *shape[2:]):
        v = v[:, None]
    try:
        torch.broadcast_shapes(tuple(v.shape), tuple(shape))
    except RuntimeError:
        raise ValueError(
            f"valid {tuple(v.shape)} does not fit masks {tuple(shape)}: give (H, W), (B, H, W) "
            "for a batch, or a shape that broadcasts"
        ) from None
    return v > 0.5


def mean_iou(
    pred: torch.Tensor,
    target: torch.Tensor,
    threshold: float = 0.5,
    valid: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Mean hard IoU over labels (scalar); labels empty in both masks are left out
    (1.0 if every label is empty); NaN when a label has a NaN pixel (as :func:`hard_iou`'s
    per-label IoU: it was dropped as if empty, and masks of NaN scored a perfect 1.0);
    `valid` as in :func:`hard_iou`."""
    iou = hard_iou(pred, target, threshold, empty=EMPTY_MARK, valid=valid)
    if bool(torch.isnan(iou).any()):
        return torch.tensor(float("nan"))
    present = iou <= 1.0
    return iou[present].mean() if bool(present.any()) else torch.tensor(1.0)


#: `hard_iou`'s `empty` that `mean_iou` uses to tell a label empty in both masks (no IoU is
#: above 1) from one with a NaN pixel
EMPTY_MARK = 2.0


@register_loss("soft_iou")
def soft_iou_loss(
    pred: torch.Tensor, target: torch.Tensor, reduction: str = "mean", eps: float = 1e-6
) -> torch.Tensor:
    """Soft IoU loss ``1 - sum(x y) / (sum(x + y - x y) + eps)`` per label (NEO-3DF code).

    pred, target: (L,H,W) or (B,L,H,W) in [0,1]. Sums run over pixels (and over the batch
    unless ``reduction="none_per_image"``). ``reduction``: "none" -> (L,), "none_per_image" ->
    (B,L) (batched input), "mean" / "sum" over labels -> scalar. A label empty in both masks
    gives loss 0 with zero gradient; ``eps`` keeps the ratio finite near that case.
    Differentiable in pred (and target)."""
    pred, target = _as_float(pred, target)
    dims = _iou_dims(pred, reduction)
    inter = (pred * target).sum(dim=dims)
    union = (pred + target - pred * target).sum(dim=dims)
    return _iou_reduce(inter, union, reduction, eps)


@register_loss("fuzzy_iou")
def fuzzy_iou_loss(
    pred: torch.Tensor, target: torch.Tensor, reduction: str = "mean", eps: float = 1e-6
) -> torch.Tensor:
    """Fuzzy IoU loss ``1 - sum(min(x, y)) / (sum(max(x, y)) + eps)`` per label.

    The Jaccard index of fuzzy sets: equal to the IoU for hard masks, and for soft masks 0 only
    at x = y (min <= max pixelwise), unlike :func:`soft_iou_loss`, whose product form rewards
    growing x past a soft y (d/dx of sum(xy)/sum(x + y - xy) at x = y is > 0 where 0 < y < 1),
    which biases fits of blurred masks toward dilated shapes. Same shapes, reductions and
    empty-label handling as :func:`soft_iou_loss`; (sub)differentiable in pred and target."""
    pred, target = _as_float(pred, target)
    dims = _iou_dims(pred, reduction)
    inter = torch.minimum(pred, target).sum(dim=dims)
    union = torch.maximum(pred, target).sum(dim=dims)
    return _iou_reduce(inter, union, reduction, eps)


def _iou_dims(pred: torch.Tensor, reduction: str) -> tuple:
    """Dimensions summed per label: (H, W), plus the batch unless per image or (L, H, W)."""
    per_image = reduction == "none_per_image"
    return (-2, -1) if (per_image or pred.ndim == 3) else (0, -2, -1)


def _iou_reduce(inter, union, reduction: str, eps: float) -> torch.Tensor:
    """1 - inter / (union + eps) per label (0 for labels empty in both; NaN where a mask has
    a NaN pixel, so that a run's finiteness check sees it), then `reduction`."""
    loss = 1.0 - inter / (union + eps)
    loss = torch.where(union == 0, torch.zeros_like(loss), loss)
    if reduction in ("none", "none_per_image"):
        return loss
    if reduction == "mean":
        return loss.mean()
    if reduction == "sum":
        return loss.sum()
    raise ValueError(f"unknown reduction {reduction!r}")


def _colours(label_names: Sequence[str]) -> np.ndarray:
    return np.array(
        [SEGMENT_COLOURS.get(n, _FALLBACK[i % len(_FALLBACK)]) for i, n in enumerate(label_names)],
        dtype=np.uint8,
    )


def umi_map(
    pred: torch.Tensor,
    target: torch.Tensor,
    label_names: Sequence[str] = FACE_SEGMENTS,
    threshold: float = 0.5,
    background: tuple[int, int, int] = (0, 0, 0),
) -> np.ndarray:
    """Union-minus-intersection image: (L,H,W) masks -> uint8 (H,W,3).

    A pixel in the union but not the intersection of a label's pred and target gets that
    label's colour (:data:`SEGMENT_COLOURS`, by name). Labels are painted in order, later on
    top, except "skin", which is painted first so that the small parts stay visible on top of
    it. Other pixels are ``background``."""
    _check(pred, target)
    if pred.ndim != 3:
        raise ValueError("umi_map takes one image: (L,H,W)")
    if len(label_names) != pred.shape[0]:
        raise ValueError(f"{len(label_names)} label names for {pred.shape[0]} labels")
    p = (pred > threshold).cpu().numpy()
    t = (target > threshold).cpu().numpy()
    umi = p ^ t  # union minus intersection
    cols = _colours(label_names)
    img = np.empty(p.shape[1:] + (3,), dtype=np.uint8)
    img[:] = np.asarray(background, dtype=np.uint8)
    order = sorted(range(len(label_names)), key=lambda k: label_names[k] != "skin")
    for k in order:  # loop over labels, not pixels
        img[umi[k]] = cols[k]
    return img


def umi_image(
    pred: torch.Tensor,
    target: torch.Tensor,
    label_names: Sequence[str] = FACE_SEGMENTS,
    threshold: float = 0.5,
    scale: int = 1,
) -> tuple[np.ndarray, float]:
    """The UMI map (uint8 sRGB (H*scale, W*scale, 3)) with "IoU = 0.xxx" (mean over labels
    present) printed at the bottom-left and one line per label at the top-left, like NEO-3DF
    Fig. 3, and that mean IoU. ``scale`` enlarges the image (nearest) before the text is drawn."""
    from PIL import Image, ImageDraw

    img = umi_map(pred, target, label_names, threshold)
    if scale > 1:
        img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    iou = hard_iou(pred, target, threshold, empty=float("nan"))
    miou = float(mean_iou(pred, target, threshold))
    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    cols = _colours(label_names)
    y = 2
    for k, name in enumerate(label_names):
        if not np.isnan(float(iou[k])):
            draw.text((2, y), f"{name}: {float(iou[k]):.3f}", fill=tuple(int(c) for c in cols[k]))
            y += 11
    draw.text((2, im.height - 13), f"IoU = {miou:.3f}", fill=(255, 255, 255))
    return np.asarray(im, dtype=np.uint8), miou


def write_umi_png(
    path,
    pred: torch.Tensor,
    target: torch.Tensor,
    label_names: Sequence[str] = FACE_SEGMENTS,
    threshold: float = 0.5,
    scale: int = 1,
) -> float:
    """Write :func:`umi_image` as a PNG (atomically, `framework.imaging.files.write_png`).
    Returns the mean IoU."""
    from drlab.framework.imaging.files import write_png

    img, miou = umi_image(pred, target, label_names, threshold, scale)
    write_png(path, img)
    return miou
