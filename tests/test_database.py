"""The synthetic database: deterministic from its config, the same with 1 or 2 processes,
cached on disk by a hash of the content-relevant config."""

import numpy as np

from drlab.runs.wrinkles.database import DatabaseConfig, build_database, config_hash
from drlab.runs.wrinkles.microgeometry import SimParams, simulate


def test_parallel_build_is_deterministic_and_cached(tmp_path):
    cfg1 = DatabaseConfig(n_maps=12, size=32, seed=3, workers=1)
    cfg2 = DatabaseConfig(n_maps=12, size=32, seed=3, workers=2)
    assert config_hash(cfg1) == config_hash(cfg2)  # workers do not change the content
    assert config_hash(cfg1) != config_hash(DatabaseConfig(n_maps=13, size=32, seed=3))
    a = build_database(cfg1, cache=tmp_path / "a", progress=False)
    b = build_database(cfg2, cache=tmp_path / "b", progress=False)
    assert not a.info["cached"] and a.maps.shape == (12, 32, 32) and a.z.shape == (12, 11)
    assert np.array_equal(a.maps, b.maps) and np.array_equal(a.z, b.z)
    # entry i is the simulator's map of its parameters and seed
    i = 5
    ref = simulate(SimParams.from_unit(a.z[i]), 32, seed=int(a.seeds[i]))
    assert np.allclose(a.maps[i], ref, atol=2e-3 * np.abs(ref).max())
    again = build_database(cfg1, cache=tmp_path / "a", progress=False)
    assert again.info["cached"] and np.array_equal(again.maps, a.maps)
    # parameters cover the box: every coordinate spans most of [0, 1]
    assert (a.z.max(0) - a.z.min(0) > 0.4).all()


def _changed(value):
    """Another value of a config field's type."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 1.5 + 0.01
    if isinstance(value, str):
        return value + "x"
    raise TypeError(value)


def test_every_cache_key_of_the_build_follows_every_field_that_changes_its_content():
    """The database, regressor and generator caches are keyed by every field that changes what
    they hold (a cached database of the old `levels`, or a regressor trained on another
    database, would load as `cached` and be silently wrong); only the documented exceptions
    (the database's `workers`, the generator's `trails`, chosen at load time) leave a key as it
    is, and a generator trained without fine-tuning does not depend on the database."""
    from dataclasses import asdict, fields, replace

    from drlab.runs.wrinkles import generator, regressor

    keyed = {
        "database": (DatabaseConfig(), lambda c: config_hash(c), {"workers"}),
        "regressor": (
            regressor.RegressorConfig(),
            lambda c: regressor.config_hash(c, "db1"),
            set(),
        ),
        "generator": (
            generator.GeneratorConfig(),
            lambda c: generator.config_hash(c, "db1"),
            {"trails"},
        ),
    }
    for what, (cfg, key, ignored) in keyed.items():
        base = key(cfg)
        assert key(replace(cfg)) == base, what
        for f in fields(cfg):
            other = replace(cfg, **{f.name: _changed(asdict(cfg)[f.name])})
            assert (key(other) == base) == (f.name in ignored), (what, f.name)
    assert regressor.config_hash(regressor.RegressorConfig(), "db2") != regressor.config_hash(
        regressor.RegressorConfig(), "db1"
    )
    g = generator.GeneratorConfig()
    assert generator.config_hash(g, "db2") != generator.config_hash(g, "db1")
    g0 = replace(g, finetune_steps=0)
    assert generator.config_hash(g0, "db2") == generator.config_hash(g0, "db1")
