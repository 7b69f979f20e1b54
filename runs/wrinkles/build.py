"""The one-off build of the learned methods: database -> regressor, and the generator.

Each part is cached on disk (`database.cache_dir()`, i.e. DRLAB_CACHE_DIR or
~/.cache/drlab, + /wrinkles) under a hash of its config (the regressor's hash includes the
database's), deterministic from the config, and reports the seconds its first build took,
apart from any fit's time (as the seed reports its 7 h / 5 days of training apart from the
80 s per fit).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

from drlab.framework.errors import ConfigError
from drlab.runs.wrinkles.database import DatabaseConfig
from drlab.runs.wrinkles.generator import GeneratorConfig
from drlab.runs.wrinkles.regressor import RegressorConfig


@dataclass
class BuildConfig:
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    """simulated maps of the regressor and the nearest-neighbour initialiser"""
    regressor: RegressorConfig = field(default_factory=RegressorConfig)
    """the VGG-11+GAP regressor (map and shading networks)"""
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    """the differentiable generator G (its edge-weight model)"""

    def __post_init__(self):
        validate_build(self)


def _positive(prefix: str, obj, names) -> None:
    for n in names:
        v = getattr(obj, n)
        if v < 1:
            raise ConfigError(f"{prefix}.{n}={v}: must be >= 1")


def validate_build(b: BuildConfig, prefix: str = "build") -> None:
    """ConfigError("KEY=VALUE: problem") for an unusable build config."""
    db, rg, gn = b.database, b.regressor, b.generator
    if isinstance(db, dict) or isinstance(rg, dict) or isinstance(gn, dict):
        return  # OmegaConf builds the nested dataclasses later
    _positive(f"{prefix}.database", db, ("n_maps", "workers", "levels"))
    if db.n_maps < 10:
        raise ConfigError(f"{prefix}.database.n_maps={db.n_maps}: need >= 10 (a held-out tenth)")
    if not 32 <= db.size <= 1024 or db.size % 32:
        raise ConfigError(
            f"{prefix}.database.size={db.size}: must be a multiple of 32 in [32, 1024]"
        )
    if db.levels not in (1, 2, 3):
        raise ConfigError(f"{prefix}.database.levels={db.levels}: must be 1, 2 or 3")
    _positive(f"{prefix}.regressor", rg, ("width", "fc", "steps", "batch"))
    if rg.crop % 32 or rg.crop < 32 or rg.crop > db.size:
        raise ConfigError(
            f"{prefix}.regressor.crop={rg.crop}: must be a multiple of 32 in [32, database.size]"
        )
    if not 0 < rg.val_fraction < 0.5:
        raise ConfigError(f"{prefix}.regressor.val_fraction={rg.val_fraction}: must be in (0, 0.5)")
    if not 0 <= rg.dropout < 1:
        raise ConfigError(f"{prefix}.regressor.dropout={rg.dropout}: must be in [0, 1)")
    if rg.lr <= 0 or gn.lr <= 0:
        raise ConfigError(f"{prefix}.*.lr: learning rates must be > 0 (got {rg.lr}, {gn.lr})")
    _positive(
        f"{prefix}.generator",
        gn,
        ("hidden", "param_samples", "edges_per_level", "steps", "batch", "test_params"),
    )
    _positive(f"{prefix}.generator", gn, ("finetune_batch",))
    if gn.trails not in ("learned", "simulator"):
        raise ConfigError(f"{prefix}.generator.trails={gn.trails}: choose learned or simulator")
    if gn.finetune_steps < 0:
        raise ConfigError(f"{prefix}.generator.finetune_steps={gn.finetune_steps}: must be >= 0")
    if gn.finetune_lr <= 0 or gn.finetune_map_weight < 0:
        raise ConfigError(
            f"{prefix}.generator.finetune_lr={gn.finetune_lr}: must be > 0 (map weight >= 0)"
        )


@dataclass
class Build:
    database: object
    regressor: object
    generator: object
    database_hash: str
    info: dict


def build_all(cfg: BuildConfig, cache=None, log=print, progress: Optional[bool] = None) -> Build:
    """Database, regressor and generator for `cfg`, each from the cache when present.
    info: {"database": {...}, "regressor": {...}, "generator": {...}} with "seconds" (of the
    first build) and "cached"; "load_seconds" is this call's time."""
    from drlab.runs.wrinkles import database as dbm
    from drlab.runs.wrinkles.fitting import torch_threads
    from drlab.runs.wrinkles.generator import build_generator
    from drlab.runs.wrinkles.regressor import build_regressor

    with torch_threads(1):  # a shared 2-core machine: one torch thread (see fitting)
        t0 = time.time()
        db = dbm.build_database(cfg.database, cache=cache, log=log, progress=progress)
        h = dbm.config_hash(cfg.database)
        t1 = time.time()
        reg = build_regressor(db, h, cfg.regressor, cache=cache, log=log, progress=progress)
        t2 = time.time()
        gen, ginfo = build_generator(
            cfg.generator,
            cfg.database.size,
            cache=cache,
            log=log,
            progress=progress,
            db=db,
            db_hash=h,
        )
        t3 = time.time()

    def short(info, secs):
        keep = {k: v for k, v in info.items() if k not in ("val_rms_target",)}
        keep["load_seconds"] = secs
        return keep

    info = {
        "database": short(db.info, t1 - t0),
        "regressor": short(reg.info, t2 - t1),
        "generator": short(ginfo, t3 - t2),
    }
    info["seconds_total_first_build"] = float(
        sum(info[k].get("seconds", 0.0) for k in ("database", "regressor", "generator"))
    )
    return Build(db, reg, gen, h, info)
