"""Texture loss and the optimisers: analytic checks, database look-up equivalence, budgets."""

import numpy as np
import pytest
import torch

from drlab.losses.texture import (
    TextureTarget,
    raw_statistics,
    shading_mse,
    texture_loss,
    texture_plus_mse,
)
from drlab.runs.wrinkles.fitting import (
    METHODS,
    ShadingObjective,
    SyntheticDatabase,
    cmaes,
    fit,
    param_error,
    pso,
)
from drlab.runs.wrinkles.microgeometry import SimParams, simulate


def _img(seed, n=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, n, 3, generator=g)


def test_texture_loss_zero_for_identical_and_scale_invariant():
    a = _img(0)
    assert float(texture_loss(a, a)) == pytest.approx(0.0, abs=1e-10)
    b = _img(1) ** 2
    l1 = float(texture_loss(b, a))
    assert l1 > 0
    assert float(texture_loss(3 * b, 3 * a)) == pytest.approx(l1, rel=1e-4)
    assert float(texture_plus_mse(a, a)) == pytest.approx(0.0, abs=1e-10)
    assert float(shading_mse(2 * a, a)) == pytest.approx(
        float((a**2).mean() / a.mean() ** 2), rel=1e-5
    )


def test_texture_loss_sees_statistics_not_pixels():
    """Two realisations of the same parameters are closer in texture loss than a different
    orientation, although their pixel MSE is not smaller."""
    p = SimParams(orient_u=0.9, orient_v=0.0, noise_strength=0.0)
    q = SimParams(orient_u=0.0, orient_v=0.9, noise_strength=0.0)
    a, b, c = (torch.as_tensor(simulate(x, 96, seed=s)) for x, s in ((p, 0), (p, 1), (q, 1)))
    a, b, c = a - a.mean() + 3, b - b.mean() + 3, c - c.mean() + 3
    assert float(texture_loss(b, a)) * 5 < float(texture_loss(c, a))


def test_raw_statistics_reproduce_the_loss():
    t = _img(2)
    T = TextureTarget(t)
    xs = [_img(3), _img(4) ** 3]
    raws = [raw_statistics(x) for x in xs]
    batched = [
        tuple(torch.stack([r[l][k] for r in raws]) for k in range(3)) for l in range(len(raws[0]))
    ]
    lr = T.loss_raw(batched)
    for i, x in enumerate(xs):
        assert float(lr[i]) == pytest.approx(float(T.loss(x)), rel=1e-4)


def _quadratic(opt):
    calls = []

    def f(z):
        calls.append(1)
        return float(((np.asarray(z) - opt) ** 2).sum())

    return f, calls


@pytest.mark.parametrize("method", ["pso", "cmaes"])
def test_optimisers_respect_budget_and_minimise(method):
    opt = np.linspace(0.2, 0.8, 11)
    f, calls = _quadratic(opt)
    if method == "pso":
        z, v = pso(f, 300, swarm=10, seed=0)
    else:
        z, v = cmaes(f, 300, popsize=10, seed=0)
    assert len(calls) <= 300
    assert v == pytest.approx(f(z))
    assert v < 0.05


def test_param_error_ignores_orientation_sign():
    p = SimParams(orient_u=0.6, orient_v=0.2)
    q = SimParams(orient_u=-0.6, orient_v=-0.2)
    assert param_error(p.to_unit(), q.to_unit()) == pytest.approx(0.0, abs=1e-12)
    assert param_error(p.to_unit(), SimParams(orient_u=0.0, orient_v=0.6).to_unit()) > 0


def test_every_method_fits_within_budget_on_a_tiny_patch():
    from drlab.scenes.skin_patch import SkinPatch

    sp = SkinPatch(48, spp=2)
    lights = [[0.6, 0.2, 1.5]]
    P = SimParams(pore_distance=0.12)
    with torch.no_grad():
        tg = [sp.render(simulate(P, 48, seed=9), light_pos=lights[0])]
    db = SyntheticDatabase.build(ShadingObjective(sp, lights, tg), n_samples=12, seed=5)
    assert db.z.shape == (12, 11)
    for m in METHODS:
        obj = ShadingObjective(sp, lights, tg, sim_seed=1)
        r = fit(m, obj, budget=15, popsize=5, database=db, seed=0)
        assert 0 < r.evaluations <= 15
        assert np.isfinite(r.loss) and r.loss == pytest.approx(min(obj.history))
        assert r.params.validate() is not None
        with pytest.raises(Exception):
            fit(m, obj, budget=15, database=db)  # not a fresh objective


def test_shading_targets_from_an_exr_displacement_map(tmp_path):
    from drlab.framework.imaging.files import write_exr
    from drlab.runs.wrinkles.fitting import shading_targets
    from drlab.scenes.skin_patch import SkinPatch

    sp = SkinPatch(32, spp=2)
    h = simulate(SimParams(pore_distance=0.15), 32, seed=2)
    write_exr(tmp_path / "disp.exr", h[..., None])
    a = shading_targets(sp, tmp_path / "disp.exr", [[0.5, 0.2, 1.5]])
    b = shading_targets(sp, h, [[0.5, 0.2, 1.5]])
    assert len(a) == 1 and torch.allclose(a[0], b[0])
