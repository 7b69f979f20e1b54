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
