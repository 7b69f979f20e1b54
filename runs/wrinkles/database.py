"""The synthetic database of simulated displacement maps (seed B.1's 50k-map database, scaled).

`build_database(cfg)` draws `n_maps` random parameter vectors (`microgeometry.random_params`,
uniform in the box, orientation uniform on the disk) and simulates one map each at `size` px
with its own simulation seed, in parallel over a process pool with a progress bar. Everything
is deterministic from the config: entry i has parameters from the i-th draw of
`default_rng([seed, 0xDB])` and simulation seed `SEED_OFFSET + seed * 1_000_003 + i` (disjoint
from the experiment's target and fit seeds). The result is cached on disk under
`cache_dir()/wrinkles/` by a hash of the config, so a second build is a file read.

Stored: maps (N, size, size) float16 (depth units; |h| < ~3, so float16 keeps ~1e-3),
z (N, 11) unit-cube parameters, seeds (N,), and the build info (seconds, workers).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np

SEED_OFFSET = 10_000_000
VERSION = 1


@dataclass
class DatabaseConfig:
    n_maps: int = 5000  # simulated maps (the issue asks >= 5,000; fewer do not let G's maps pass)
    size: int = 128  # map resolution in px (the fit's resolution)
    seed: int = 7  # parameter draws and simulation seeds
    levels: int = 2  # simulation levels (the seed found 2 best)
    workers: int = 2  # processes of the build (results do not depend on it)


def cache_dir() -> Path:
    """`DRLAB_CACHE_DIR` or ~/.cache/drlab, + /wrinkles."""
    d = os.environ.get("DRLAB_CACHE_DIR")
    return (Path(d) if d else Path.home() / ".cache" / "drlab") / "wrinkles"


def config_hash(cfg: DatabaseConfig) -> str:
    """Hash of everything that changes the content (not `workers`)."""
    d = asdict(cfg)
    d.pop("workers")
    blob = json.dumps({"database": d, "version": VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def save_blob(path: Path, obj) -> None:
    """torch.save `obj` to `path` atomically."""
    import torch

    from drlab.framework.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_blob(path: Path):
    """The object saved at `path`, or None when missing or unreadable (rebuilt then)."""
    import torch

    if not Path(path).is_file():
        return None
    try:
        return torch.load(path, weights_only=False)
    except Exception:
        return None


def draw_parameters(cfg: DatabaseConfig) -> tuple[np.ndarray, np.ndarray]:
    """(z (N, 11) unit parameters, sim seeds (N,)) of the database entries."""
    from drlab.runs.wrinkles.microgeometry import random_params

    rng = np.random.default_rng([cfg.seed, 0xDB])
    z = np.stack([random_params(rng).to_unit() for _ in range(cfg.n_maps)])
    seeds = SEED_OFFSET + cfg.seed * 1_000_003 + np.arange(cfg.n_maps)
    return z, seeds


def _simulate_chunk(args) -> np.ndarray:
    z, seeds, size, levels = args
    from drlab.runs.wrinkles.microgeometry import SimParams, simulate

    return np.stack(
        [
            simulate(SimParams.from_unit(zz), size, seed=int(s), levels=levels).astype(np.float16)
            for zz, s in zip(z, seeds)
        ]
    )


@dataclass
class Database:
    maps: np.ndarray  # (N, size, size) float16
    z: np.ndarray  # (N, 11) unit parameters
    seeds: np.ndarray  # (N,) simulation seeds
    info: dict

    def __len__(self) -> int:
        return len(self.z)


def build_database(
    cfg: DatabaseConfig, cache: Optional[Path] = None, log=print, progress: Optional[bool] = None
) -> Database:
    """The database for `cfg`: read from the cache, or simulated (process pool) and cached."""
    d = cache_dir() if cache is None else Path(cache)
    path = d / f"database-{config_hash(cfg)}.pt"
    blob = load_blob(path)
    if blob is not None:
        return Database(
            blob["maps"], blob["z"], blob["seeds"], dict(blob["info"], cached=True, path=str(path))
        )
    from tqdm import tqdm

    t0 = time.time()
    z, seeds = draw_parameters(cfg)
    chunk = max(1, min(50, cfg.n_maps // (4 * max(1, cfg.workers)) or 1))
    jobs = [
        (z[i : i + chunk], seeds[i : i + chunk], cfg.size, cfg.levels)
        for i in range(0, cfg.n_maps, chunk)
    ]
    log(f"database: simulating {cfg.n_maps} maps at {cfg.size} px on {cfg.workers} process(es)")
    off = None if progress is None else not progress  # None: a bar only on a terminal
    bar = tqdm(total=cfg.n_maps, desc="database", disable=off, leave=False)
    parts = []
    if cfg.workers > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as ex:
            for j, out in zip(jobs, ex.map(_simulate_chunk, jobs)):
                parts.append(out)
                bar.update(len(j[0]))
    else:
        for j in jobs:
            parts.append(_simulate_chunk(j))
            bar.update(len(j[0]))
    bar.close()
    maps = np.concatenate(parts)
    info = {
        "seconds": time.time() - t0,
        "n_maps": int(cfg.n_maps),
        "size": int(cfg.size),
        "workers": int(cfg.workers),
        "config": asdict(cfg),
    }
    save_blob(path, {"maps": maps, "z": z, "seeds": seeds, "info": info})
    return Database(maps, z, seeds, dict(info, cached=False, path=str(path)))
