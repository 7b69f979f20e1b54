"""Texture statistics over a fixed, weight-free filter bank (multi-scale oriented filters).

The bank (built with kornia) replaces the pre-trained VGG of the seed's style/texture losses
(no weights are downloaded): a Gaussian pyramid (`kornia.geometry.transform.build_pyramid`) and,
at every level, the low-pass image plus first- and second-derivative-of-Gaussian responses
(`kornia.filters.spatial_gradient`, orders 1 and 2) steered to `n_orient` orientations:

    G1(theta) = cos(theta) dI/dx + sin(theta) dI/dy
    G2(theta) = cos^2 dxx + 2 cos sin dxy + sin^2 dyy

Shapes: images (B, C, H, W) or (H, W, C) / (H, W) (converted to (1, 1, H, W) grey by channel
mean). Features per level: (B, 1 + 2 n_orient, H_l, W_l). Losses are scalars, scale-normalised
by the target's mean intensity so that they do not depend on the light's power, and every
filter channel is divided by the target's standard deviation of that channel (relative units:
the Gram matrix of the target is then a correlation matrix).
"""

from __future__ import annotations

import math
from typing import List

import kornia
import torch

from drlab.framework.lab.registry import register_loss


def as_grey(img: torch.Tensor) -> torch.Tensor:
    """(H, W), (H, W, C) with C in 1, 3, 4, or (B, C, H, W) -> (B, 1, H, W) float32 (mean
    over channels). A 3-D image of another last size (a (3, H, W) image, channels first) is
    refused: read as a batch of grey images it gave another loss."""
    x = torch.as_tensor(img, dtype=torch.float32)
    if x.ndim == 2:
        x = x[None, None]
    elif x.ndim == 3:
        if x.shape[-1] not in (1, 3, 4):
            raise ValueError(
                f"image of shape {tuple(x.shape)}: a 3-D image is (H, W, C) with C = 1, 3 "
                "or 4 (channels first: add a batch dimension, (1, C, H, W))"
            )
        x = x.permute(2, 0, 1)[None]
    elif x.ndim != 4:
        raise ValueError(f"image must have 2, 3 or 4 dims, got shape {tuple(x.shape)}")
    return x.mean(1, keepdim=True)


_BANK_CACHE: dict = {}


#: changes whenever the bank's responses change (part of the cache keys of what was trained
#: with this loss: the wrinkles generator). 2: d2/dxdy at its true scale (stop 48)
BANK_VERSION = 2


def _derivative_bank() -> torch.Tensor:
    """(5, 1, 3, 3): d/dx, d/dy, d2/dx2, d2/dxdy, d2/dy2 as central differences, each the
    derivative itself on a quadratic (per pixel, per pixel^2), built from kornia's 'diff'
    kernels: the first-order ones are 2x the central difference and its mixed second-order one
    4x (its [1, -2, 1] kernels are already exact), so steering G2 with them weighed the mixed
    term 4x at the diagonal orientations (before stop 48)."""
    if "k" not in _BANK_CACHE:
        k1 = kornia.filters.get_spatial_gradient_kernel2d("diff", 1)  # (2, 3, 3)
        k1 = k1 / k1.abs().sum((-2, -1), keepdim=True)  # [-1, 0, 1] / 2
        k2 = kornia.filters.get_spatial_gradient_kernel2d("diff", 2).clone()  # (3, 3, 3)
        k2[1] = k2[1] / 4  # (f(+1,+1) - f(+1,-1) - f(-1,+1) + f(-1,-1)) / 4
        _BANK_CACHE["k"] = torch.cat([k1, k2], 0)[:, None].float()
    return _BANK_CACHE["k"]


def filter_bank(img: torch.Tensor, n_scales: int = 4, n_orient: int = 4) -> List[torch.Tensor]:
    """Per-scale feature maps [(B, 1 + 2 n_orient, H_l, W_l)] of a (B, 1, H, W) image."""
    pyr = kornia.geometry.transform.build_pyramid(img, max_level=n_scales, border_type="reflect")
    th = torch.arange(n_orient, dtype=torch.float32) * math.pi / n_orient
    c, s = torch.cos(th)[None, :, None, None], torch.sin(th)[None, :, None, None]
    bank = _derivative_bank()
    out = []
    for lvl in pyr[:n_scales]:
        sm = kornia.filters.gaussian_blur2d(lvl, (5, 5), (1.0, 1.0), border_type="reflect")
        g = torch.nn.functional.conv2d(
            torch.nn.functional.pad(sm, (1, 1, 1, 1), mode="replicate"), bank
        )
        gx, gy, gxx, gxy, gyy = (g[:, i : i + 1] for i in range(5))
        o1 = c * gx + s * gy
        o2 = c * c * gxx + 2 * c * s * gxy + s * s * gyy
        out.append(torch.cat([sm, o1, o2], 1))
    return out


def _stats(feats: List[torch.Tensor], scales: List[torch.Tensor] = None):
    """Per level: (B, 3C) [mean, std, mean |.|] and (B, C, C) covariance of the channels,
    after dividing channel k of level l by scales[l][k] (the target's std: relative units)."""
    mv, gr, sc = [], [], []
    for i, f in enumerate(feats):
        b, ch = f.shape[:2]
        flat = f.reshape(b, ch, -1)
        mean = flat.mean(-1)
        cen = flat - mean[..., None]
        cov = cen @ cen.transpose(1, 2) / flat.shape[-1]
        var = torch.diagonal(cov, dim1=1, dim2=2)
        if scales is None:
            s = var.detach().mean(0).clamp_min(1e-12).sqrt()
        else:
            s = scales[i]
        sc.append(s)
        absmean = flat.abs().mean(-1) / s
        std = (var.clamp_min(1e-20)).sqrt() / s
        mv.append(torch.cat([mean / s, std, absmean], 1))
        gr.append(cov / (s[:, None] * s[None, :]))
    return mv, gr, sc


def texture_statistics(img, n_scales: int = 4, n_orient: int = 4) -> torch.Tensor:
    """Flat (B, D) vector of mean / std / mean-|.| of every filter channel at every scale,
    divided by the image's mean intensity (a compact texture descriptor, e.g. for regression)."""
    x = as_grey(img)
    norm = x.mean((1, 2, 3), keepdim=True).clamp_min(1e-8)
    feats = filter_bank(x / norm, n_scales, n_orient)
    ones = [torch.ones(f.shape[1]) for f in feats]
    mv, _, _ = _stats(feats, ones)
    return torch.cat(mv, 1)


class TextureTarget:
    """Cached statistics of a target image: `loss(pred)` == texture_loss(pred, target)."""

    def __init__(
        self,
        target,
        kind: str = "both",
        n_scales: int = 4,
        n_orient: int = 4,
        gram_weight: float = 1.0,
    ):
        if kind not in ("meanvar", "gram", "both"):
            raise ValueError(f"texture loss kind {kind!r}: choose meanvar, gram or both")
        self.kind, self.n_scales, self.n_orient, self.gram_weight = (
            kind,
            n_scales,
            n_orient,
            gram_weight,
        )
        y = as_grey(target).detach()
        self.norm = y.mean().clamp_min(1e-8)
        self.mv, self.gr, self.sc = _stats(filter_bank(y / self.norm, n_scales, n_orient))

    def loss(self, pred) -> torch.Tensor:
        x = as_grey(pred)
        mx, gx, _ = _stats(filter_bank(x / self.norm, self.n_scales, self.n_orient), self.sc)
        loss = x.new_zeros(())
        for a, b, ga, gb in zip(mx, self.mv, gx, self.gr):
            if self.kind in ("meanvar", "both"):
                loss = loss + ((a - b) ** 2).mean()
            if self.kind in ("gram", "both"):
                loss = loss + self.gram_weight * ((ga - gb) ** 2).mean()
        return loss


def raw_statistics(img, n_scales: int = 4, n_orient: int = 4) -> List[tuple]:
    """Per level (mean (C,), covariance (C, C), mean |.| (C,)) of the filter responses of the
    un-normalised grey image (B = 1). Responses are linear in the image, so
    `TextureTarget.loss_raw` can score stored statistics against any target without the image
    (used for database look-ups)."""
    x = as_grey(img)
    out = []
    for f in filter_bank(x, n_scales, n_orient):
        flat = f.reshape(f.shape[1], -1)
        mean = flat.mean(-1)
        cen = flat - mean[:, None]
        out.append((mean, cen @ cen.T / flat.shape[-1], flat.abs().mean(-1)))
    return out


def raw_statistics_batch(imgs, n_scales: int = 4, n_orient: int = 4) -> List[tuple]:
    """`raw_statistics` of a batch: imgs (B, H, W) / (B, C, H, W) -> per level
    (mean (B, C'), covariance (B, C', C'), mean |.| (B, C')), the layout `loss_raw` takes."""
    x = torch.as_tensor(imgs, dtype=torch.float32)
    x = x[:, None] if x.ndim == 3 else x.mean(1, keepdim=True)
    out = []
    for f in filter_bank(x, n_scales, n_orient):
        flat = f.reshape(f.shape[0], f.shape[1], -1)
        mean = flat.mean(-1)
        cen = flat - mean[..., None]
        out.append((mean, cen @ cen.transpose(1, 2) / flat.shape[-1], flat.abs().mean(-1)))
    return out


def _loss_raw(self, raws: List[tuple]) -> torch.Tensor:
    """Texture loss of (batched) raw statistics: raws[l] = (mean (N, C), cov (N, C, C),
    absmean (N, C)); returns (N,). Equals `loss(image)` for the image's raw statistics."""
    n = self.norm
    out = 0.0
    for (mean, cov, am), b, gb, s in zip(raws, self.mv, self.gr, self.sc):
        var = torch.diagonal(cov, dim1=-2, dim2=-1)
        m = mean / n / s
        sd = (var.clamp_min(1e-20)).sqrt() / n / s
        a = am / n / s
        mv = torch.cat([m, sd, a], -1)
        g = cov / (n * n) / (s[:, None] * s[None, :])
        if self.kind in ("meanvar", "both"):
            out = out + ((mv - b) ** 2).mean(-1)
        if self.kind in ("gram", "both"):
            out = out + self.gram_weight * ((g - gb) ** 2).mean((-2, -1))
    return out


TextureTarget.loss_raw = _loss_raw


@register_loss("texture")
def texture_loss(
    pred, target, kind: str = "both", n_scales: int = 4, n_orient: int = 4, gram_weight: float = 1.0
) -> torch.Tensor:
    """Texture loss between two images (scalar, >= 0; 0 for identical images).

    kind: "meanvar" (mean, std and mean absolute response per channel and scale), "gram"
    (channel covariance (Gram) matrices per scale) or "both". Both images are divided by the
    target's mean intensity first, each channel by the target's std of that channel.
    """
    return TextureTarget(target, kind, n_scales, n_orient, gram_weight).loss(pred)


texture_loss.prepare = lambda target, **kw: TextureTarget(target, **kw).loss


@register_loss("shading_mse")
def shading_mse(pred, target) -> torch.Tensor:
    """Mean squared error of two images divided by the target's mean intensity squared."""
    x, y = torch.as_tensor(pred, dtype=torch.float32), torch.as_tensor(target, dtype=torch.float32)
    _same_shape(x, y)
    return ((x - y) ** 2).mean() / y.mean().detach().clamp_min(1e-8) ** 2


def _same_shape(x: torch.Tensor, y: torch.Tensor) -> None:
    """ValueError unless the images have one shape (broadcasting (H, W, 1) against (H, W, 3)
    or a row against an image gave a number for images that do not match)."""
    if x.shape != y.shape:
        raise ValueError(f"shading_mse: images of shapes {tuple(x.shape)} and {tuple(y.shape)}")


def _prepare_mse(target):
    y = torch.as_tensor(target, dtype=torch.float32)
    scale = y.mean().clamp_min(1e-8) ** 2

    def loss(pred):
        x = torch.as_tensor(pred, dtype=torch.float32)
        _same_shape(x, y)
        return ((x - y) ** 2).mean() / scale

    return loss


shading_mse.prepare = _prepare_mse


def texture_plus_mse(pred, target, mse_weight: float = 0.01, **kw) -> torch.Tensor:
    """`texture_loss` + mse_weight * `shading_mse` (the fitting objective)."""
    return texture_loss(pred, target, **kw) + mse_weight * shading_mse(pred, target)
