"""The 8-bit previews (`framework/imaging/previews.py`) keep their documented conventions."""

import numpy as np

from drlab.framework.imaging.previews import preview, segment_palette
from drlab.framework.imaging.srgb import to_srgb8


def test_depth_previews_near_bright_far_dim_background_black():
    """Depth: near = bright (white), the far end of the foreground at 0.2 before the sRGB curve,
    background (0) black; the order of brightness follows the depth."""
    d = np.array([[0.0, 2.0, 3.0, 6.0]], np.float32)[..., None]
    p = preview(d, "depth")[0, :, 0].astype(int)
    assert p[0] == 0 and p[1] == 255 and p[1] > p[2] > p[3] > 0
    assert p[3] == int(to_srgb8(np.full((1, 1, 3), 0.2, np.float32))[0, 0, 0])


def test_normals_and_segments_previews():
    """Normals map [-1, 1] to [0, 255] per axis, background (0, 0, 0) black; segments colour a
    pixel by its label's palette colour."""
    n = np.array([[[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], np.float32)
    p = preview(n, "normals")[0].astype(int)
    assert p[0].tolist() == [128, 128, 255] and p[1].tolist() == [0, 128, 128]
    assert p[2].tolist() == [0, 0, 0]
    seg = np.zeros((1, 2, 3), np.float32)
    seg[0, 0, 1] = seg[0, 1, 2] = 1.0
    got = preview(seg, "segments")[0].astype(int)
    want = np.round(segment_palette(3)[[1, 2]] * 255).astype(int)
    assert got.tolist() == want.tolist()
