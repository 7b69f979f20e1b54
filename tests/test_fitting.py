"""Texture loss and the fits: analytic checks, database look-up equivalence, the loss registry,
evaluation budgets of every method (a gradient step counts 2), the depth-scale start, and the
gradient fit lowering its loss through G and the differentiable render."""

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
    GRADIENT_METHODS,
    METHODS,
    ShadingObjective,
    cmaes,
    depth_to_unit,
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


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """The quick (tiny) build, cached for the session (shared with the CLI and run tests)."""
    import os

    from drlab.runs.wrinkles.build import build_all
    from drlab.runs.wrinkles.experiment import WrinklesConfig, effective

    cache = tmp_path_factory.getbasetemp() / "wrinkles-cache"
    old = os.environ.get("DRLAB_CACHE_DIR")
    os.environ["DRLAB_CACHE_DIR"] = str(cache)
    try:
        return build_all(effective(WrinklesConfig(quick=True)).build, progress=False)
    finally:
        if old is None:
            os.environ.pop("DRLAB_CACHE_DIR")
        else:
            os.environ["DRLAB_CACHE_DIR"] = old


@pytest.fixture(scope="module")
def tiny():
    from drlab.scenes.skin_patch import SkinPatch

    sp = SkinPatch(64, spp=2)
    lights = [[0.6, 0.2, 1.5]]
    P = SimParams(pore_distance=0.12)
    with torch.no_grad():
        tg = [sp.render(simulate(P, 64, seed=9), light_pos=lights[0])]
    return sp, lights, tg, P


def test_every_method_fits_within_budget(build, tiny):
    from drlab.runs.wrinkles.nearest import NearestNeighbour

    sp, lights, tg, P = tiny
    nn = NearestNeighbour.from_maps(build.database.maps, build.database.z, lights)
    for m in METHODS:
        obj = ShadingObjective(sp, lights, tg, sim_seed=1)
        r = fit(
            m,
            obj,
            budget=11,
            popsize=5,
            regressor=build.regressor,
            generator=build.generator,
            nearest=nn,
            seed=0,
            polish=0.3,
        )
        assert 0 < r.evaluations <= 11 and len(obj.history) == r.evaluations
        if m in GRADIENT_METHODS:  # 2 per step + the simulator checks along the way
            n_checks = len(r.extra["simulator_checks"])
            polished = r.extra.get("polish_evaluations", 0)
            assert polished > 0 and r.evaluations == 2 * r.extra["steps"] + n_checks + polished
            assert n_checks >= 2 and r.loss <= min(f for _, f in r.extra["simulator_checks"])
        if m in ("regressor", "nearest_neighbour"):
            assert r.evaluations == 1
        assert np.isfinite(r.loss) and r.params.validate() is not None
        assert 0 <= param_error(r.z, P.to_unit()) <= 1
        with pytest.raises(Exception):
            fit(m, obj, budget=11, regressor=build.regressor, generator=build.generator, nearest=nn)


def test_unknown_depth_and_albedo(build, tiny):
    """fit_depth adds a 12th coordinate whose start is searched on the simulator: a target made
    with a 2x deeper relief is found at ~2 within the search's evaluations (the shading-contrast
    start it replaced overshoots on cast-shadow targets); fit_albedo rescales the renders'
    colour to the target's."""
    from drlab.runs.wrinkles.fitting import search_depth

    sp, lights, _, P = tiny
    with torch.no_grad():
        deep = [sp.render(simulate(P, 64, seed=1) * 2.0, light_pos=lights[0]) * 0.7]
    obj = ShadingObjective(sp, lights, deep, sim_seed=1, fit_depth=True, fit_albedo=True)
    s0 = search_depth(obj, P, evals=8)
    assert obj.evaluations == 8 and 1.8 < s0 < 2.2
    assert obj.best[0] == pytest.approx(obj(np.concatenate([P.to_unit(), [depth_to_unit(s0)]])))
    imgs = obj.render(P, depth=2.0, correct=False)
    assert np.allclose(obj.albedo_factor(imgs), 0.7, rtol=0.02)
    r = fit("pso", ShadingObjective(sp, lights, deep, sim_seed=1, fit_depth=True), 10, popsize=5)
    assert len(r.z) == 12 and 0.25 <= r.depth <= 4.0


def test_gradient_fit_lowers_its_loss(build, tiny):
    from drlab.runs.wrinkles.fitting import gradient_fit

    sp, lights, tg, P = tiny
    obj = ShadingObjective(sp, lights, tg, sim_seed=1)
    z0 = SimParams(pore_distance=0.06, pore_width=0.3).to_unit()
    z, f, info = gradient_fit(obj, build.generator, z0, budget=22, lr=0.05, checks=2)
    gl = info["generator_losses"]
    assert info["steps"] == 10 and obj.evaluations == 22
    assert [k for k, _ in info["simulator_checks"]] == [0, 10]  # the start and the end
    assert min(gl[1:]) < 0.8 * gl[0]
    assert f == min(v for _, v in info["simulator_checks"])


def test_losses_come_from_the_registry(tiny):
    from drlab.framework.errors import DrlabInputError
    from drlab.losses.texture import shading_mse, texture_loss

    sp, lights, tg, P = tiny
    obj = ShadingObjective(sp, lights, tg, losses={"texture": 1.0, "shading_mse": 0.5})
    imgs = obj.render(P, seed=3)
    want = float(texture_loss(imgs[0], tg[0]) + 0.5 * shading_mse(imgs[0], tg[0]))
    assert float(obj.loss_of(imgs)) == pytest.approx(want, rel=1e-5)
    with pytest.raises(DrlabInputError, match="nonexistent"):
        ShadingObjective(sp, lights, tg, losses={"nonexistent": 1.0})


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


def test_gradient_fit_can_optimise_the_noise_and_the_depth(build, tiny):
    from drlab.runs.wrinkles.fitting import gradient_fit

    sp, lights, tg, P = tiny
    obj = ShadingObjective(sp, lights, tg, sim_seed=1, fit_depth=True)
    z0 = np.concatenate([P.to_unit(), [0.3]])
    z, f, info = gradient_fit(obj, build.generator, z0, budget=9, fit_noise=True, checks=1)
    assert len(z) == 12 and info["steps"] == 4 and obj.evaluations == 9
    assert np.isfinite(f) and all(np.isfinite(info["generator_losses"]))


def test_the_gradient_fit_renders_the_depth_the_simulator_checks(build, tiny, monkeypatch):
    """The depth coordinate means one multiplier on both paths: the gradient fit's first render
    is G's height times `depth_from_unit(d)` (the simulator's checks), and the torch formula
    (`depth_multiplier`) agrees with it and with DEPTH_RANGE's ends and geometric middle."""
    from drlab.runs.wrinkles.fitting import (
        DEPTH_RANGE,
        depth_from_unit,
        depth_multiplier,
        gradient_fit,
    )
    from drlab.runs.wrinkles.generator import GeneratorNoise

    t = torch.tensor([0.0, 0.3, 0.5, 1.0, 1.7], dtype=torch.float64)
    want = [DEPTH_RANGE[0], depth_from_unit(0.3), 1.0, DEPTH_RANGE[1], DEPTH_RANGE[1]]
    assert depth_multiplier(t).tolist() == pytest.approx(want, rel=1e-12)
    assert depth_from_unit(0.5) == pytest.approx((DEPTH_RANGE[0] * DEPTH_RANGE[1]) ** 0.5)
    sp, lights, tg, P = tiny
    obj = ShadingObjective(sp, lights, tg, sim_seed=1, fit_depth=True)
    heights = []
    render = obj.render_height
    monkeypatch.setattr(obj, "render_height", lambda h, **kw: heights.append(h) or render(h, **kw))
    z0 = np.concatenate([P.to_unit(), [0.3]])
    gradient_fit(obj, build.generator, z0, budget=3, checks=1)
    x = torch.tensor(z0[:-1], dtype=torch.float32)
    with torch.no_grad():
        h0 = build.generator(x, GeneratorNoise(obj.sim_seed), obj.patch.size)
    # (the simulator's checks render numpy heights; the first torch one is G's first step)
    first = next(h for h in heights if isinstance(h, torch.Tensor))
    ratio = first.detach() / h0
    big = h0.abs() > 0.1 * float(h0.abs().max())
    assert torch.allclose(ratio[big], torch.tensor(depth_from_unit(0.3)), rtol=1e-5)


def test_gradient_fit_skips_a_non_finite_gradient(build, tiny):
    """A NaN gradient (seen once in a default run, at one target) skips that Adam step instead of
    turning the parameters into NaN."""
    from drlab.runs.wrinkles.fitting import gradient_fit

    sp, lights, tg, P = tiny
    calls = []

    def G(z, noise, size):
        h = build.generator(z, noise, size)
        calls.append(1)
        if len(calls) == 2:
            h.register_hook(lambda g: g * float("nan"))
        return h

    obj = ShadingObjective(sp, lights, tg, sim_seed=1)
    z, f, info = gradient_fit(obj, G, P.to_unit(), budget=9, checks=1)
    assert info["skipped_steps"] == 1 and obj.evaluations == 9
    assert np.isfinite(z).all() and np.isfinite(f)


def test_nearest_neighbour_finds_a_database_entry_from_its_own_shading(build):
    """Queried with the analytic shading of one of its own maps, `NearestNeighbour` ranks that
    entry first, with texture loss ~0 and the others above it, in ascending order."""
    from drlab.runs.wrinkles.nearest import NearestNeighbour
    from drlab.scenes.skin_patch import analytic_shading

    db = build.database
    lights = [[0.6, 0.2, 1.5], [-0.5, 0.4, 1.2]]
    nn = NearestNeighbour.from_maps(db.maps[:12], db.z[:12], lights)
    k = 7
    h = torch.as_tensor(np.asarray(db.maps[k], np.float32))[None]
    images = [analytic_shading(h, np.asarray(l, np.float64), 0.6, 0.004)[0] for l in lights]
    z, losses = nn.rank(images, 3)
    assert np.array_equal(z[0], db.z[k]) and losses[0] < 1e-6 * max(losses[1], 1e-30)
    assert np.all(np.diff(losses) >= 0) and losses[1] > 0
    z1, l1 = nn.query(images)
    assert np.array_equal(z1, db.z[k]) and l1 == losses[0]
