"""sRGB encoding and decoding: the one place drlab converts between linear RGB and sRGB, with
colour-science's CCTFs (IEC 61966-2-1)."""

from __future__ import annotations

import warnings

import numpy as np


def _colour():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour warns about optional matplotlib on import
        import colour
    return colour


def linear_to_srgb(rgb) -> np.ndarray:
    """Linear values (any shape) clipped to [0, 1] -> sRGB-encoded values in [0, 1] (float64)."""
    a = np.clip(np.nan_to_num(np.asarray(rgb, dtype=np.float64)), 0.0, 1.0)
    return np.asarray(_colour().cctf_encoding(a, function="sRGB"), dtype=np.float64)


def srgb_to_linear(rgb) -> np.ndarray:
    """sRGB-encoded values in [0, 1] (any shape) -> linear values (float64)."""
    a = np.asarray(rgb, dtype=np.float64)
    return np.asarray(_colour().cctf_decoding(a, function="sRGB"), dtype=np.float64)


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear float array -> sRGB-encoded uint8 of the same shape (rounded)."""
    return np.round(linear_to_srgb(linear) * 255).astype(np.uint8)
