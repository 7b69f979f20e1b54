"""The nearest-neighbour initialiser ("today's" database start, `fitting` database_* methods).

A set of database maps is shaded under the fit's lights (analytic Lambert model,
`scenes.skin_patch.analytic_shading`) and the raw filter-bank statistics of every shading image
are stored (`losses.texture.raw_statistics_batch`); a target's texture loss against every entry
then follows from those statistics alone (`TextureTarget.loss_raw`), without rendering.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch


class NearestNeighbour:
    """Entries z (N, 11) with per-light raw statistics; `query(images)` ranks them."""

    def __init__(self, z: np.ndarray, raws: list, seconds: float):
        self.z, self.raws, self.seconds = np.asarray(z), raws, float(seconds)

    @classmethod
    def from_maps(
        cls, maps, z, lights, side: float = 0.6, height_scale: float = 0.004, chunk: int = 64
    ) -> "NearestNeighbour":
        """maps (N, H, W) (any float dtype), z (N, 11), lights (L, 3) patch-frame positions."""
        from drlab.losses.texture import raw_statistics_batch
        from drlab.scenes.skin_patch import analytic_shading

        t0 = time.time()
        raws = []
        with torch.no_grad():
            for light in np.asarray(lights, np.float64).reshape(-1, 3):
                parts = []
                for i in range(0, len(maps), chunk):
                    h = torch.as_tensor(np.asarray(maps[i : i + chunk], np.float32))
                    parts.append(
                        raw_statistics_batch(analytic_shading(h, light, side, height_scale))
                    )
                raws.append(
                    [
                        tuple(torch.cat([p[lv][q] for p in parts]) for q in range(3))
                        for lv in range(len(parts[0]))
                    ]
                )
        return cls(z, raws, time.time() - t0)

    def losses(self, images: Sequence) -> np.ndarray:
        """(N,) texture loss of every entry against the target images (one per light)."""
        from drlab.losses.texture import TextureTarget

        if len(images) != len(self.raws):
            raise ValueError(f"{len(images)} images for {len(self.raws)} lights")
        with torch.no_grad():
            loss = sum(TextureTarget(i).loss_raw(r) for i, r in zip(images, self.raws))
        return (loss / len(self.raws)).numpy()

    def rank(self, images: Sequence, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """The k entries (z (k, 11), losses (k,)) with the smallest texture loss."""
        loss = self.losses(images)
        order = np.argsort(loss, kind="stable")[:k]
        return self.z[order], loss[order]

    def query(self, images: Sequence) -> tuple[np.ndarray, float]:
        """(z (11,), loss) of the best entry."""
        z, l = self.rank(images, 1)
        return z[0], float(l[0])
