"""The differentiable generator G: its torch rasterisation reproduces the simulator exactly on
the simulator's own graphs, its gradients w.r.t. the parameters match finite differences (slope),
its noise is deterministic and stratified, the edge model learns the trail weights, and the
texture-statistics test separates a faithful generator from a wrong one."""

import numpy as np
import pytest
import torch

from drlab.runs.wrinkles.generator import (
    EdgeModel,
    Generator,
    GeneratorConfig,
    GeneratorNoise,
    edge_training_data,
    rasterise_graphs,
    spatially_stratified,
    texture_test,
    train_edge_model,
)
from drlab.runs.wrinkles.microgeometry import SimParams, level_graphs, level_rngs, simulate

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_torch_rasterisation_reproduces_the_simulator():
    for seed, p in enumerate(
        [SimParams(), SimParams(pore_distance=0.05, orient_u=-0.3, orient_v=0.8, pore_skew=0.9)]
    ):
        g = level_graphs(p, seed=seed)
        white = level_rngs(seed, 2)[-1].standard_normal((256, 256))
        ref = simulate(p, 80, seed=seed)
        rec = rasterise_graphs(g, p, white, 80).numpy()
        assert np.abs(rec - ref).max() < 1e-5 * np.abs(ref).max()


@pytest.fixture(scope="module")
def tiny_generator():
    cfg = GeneratorConfig(hidden=16, param_samples=6, edges_per_level=300, steps=120, batch=512)
    f, w = edge_training_data(cfg)
    em, info = train_edge_model(f, w, cfg)
    return Generator(em), (f, w, info)


def test_edge_model_beats_the_best_constant(tiny_generator):
    """Pinball loss averaged over quantile levels of the trained model vs the best
    feature-independent quantile function (the empirical quantiles of all weights)."""
    G, (f, w, info) = tiny_generator
    us = torch.linspace(0.05, 0.95, 19)
    with torch.no_grad():
        model, const = [], []
        for u in us:
            y = G.edge_model.raw(f, torch.full((len(f),), float(u)))
            q = torch.quantile(w, float(u))
            pin = lambda e: torch.maximum(u * e, (u - 1) * e).mean()  # noqa: E731
            model.append(float(pin(w - y)))
            const.append(float(pin(w - q)))
    assert np.mean(model) < 0.8 * np.mean(const)


def test_gradient_wrt_parameters_matches_finite_differences(tiny_generator):
    """Directional derivative of a fixed random projection of G's map along a direction in the
    smooth parameters (widths, orientation, skew, noise, blend): autograd vs central
    differences (the lattice and the kNN graph stay fixed for small steps)."""
    G, _ = tiny_generator
    z0 = torch.tensor(SimParams(pore_distance=0.1, orient_u=0.5, orient_v=0.3).to_unit())
    noise = GeneratorNoise(3, dtype=torch.float64)
    w = torch.as_tensor(np.random.default_rng(0).normal(size=(64, 64)))
    d = torch.zeros(11, dtype=torch.float64)
    d[[1, 2, 3, 4, 5, 6, 7, 8]] = torch.tensor([0.3, -0.2, 0.5, 0.4, 0.6, -0.5, 0.3, 0.4]).double()
    z = z0.clone().requires_grad_(True)
    (G(z, noise, 64) * w).sum().backward()
    ad = float((z.grad * d).sum())
    eps = 1e-4
    with torch.no_grad():
        fp = float((G(z0 + eps * d, noise, 64) * w).sum())
        fm = float((G(z0 - eps * d, noise, 64) * w).sum())
    fd = (fp - fm) / (2 * eps)
    print(f"AD {ad:.6g} FD {fd:.6g}")
    assert abs(ad / fd - 1) < 0.1


def test_noise_is_deterministic_and_stratified():
    a, b = GeneratorNoise(5), GeneratorNoise(5)
    assert torch.equal(a.white, b.white) and torch.equal(a.lattice(0, 9)[0], b.lattice(0, 9)[0])
    assert not torch.equal(a.white, GeneratorNoise(6).white)
    spec = np.abs(np.fft.fft2(a.white.double().numpy()))
    assert np.allclose(spec, 256.0, rtol=1e-3)  # phases only: the expected white spectrum
    jit, depth = a.lattice(1, 20)
    # the simulator's distributions: jitter uniform in +-0.4 cells, depth uniform in [0.5, 1]
    assert -0.4 <= float(jit.min()) < -0.39 and 0.39 < float(jit.max()) <= 0.4
    assert 0.5 <= float(depth.min()) < 0.505 and 0.995 < float(depth.max()) <= 1.0
    for col in (jit[:, 0], jit[:, 1], depth):  # evenly spread over the simulator's ranges
        v = np.sort(col.numpy())
        lo, hi = v[0], v[-1]
        q = (np.arange(len(v)) + 0.5) / len(v)
        assert np.abs((v - lo) / (hi - lo) - q).max() < 2.0 / len(v) + 1e-6
    u = spatially_stratified(
        np.random.default_rng(0).uniform(size=(64, 2)), np.random.default_rng(1), 8
    )
    assert np.allclose(np.sort(np.floor(u * 64)), np.arange(64))


def test_texture_test_passes_the_simulator_and_fails_a_wrong_generator(monkeypatch):
    """A 'generator' that is the simulator itself (another seed) is within the test's sampling
    noise of passing; one that ignores the parameters clearly fails."""

    class SimAsG(torch.nn.Module):
        def forward(self, z, noise, size):
            return torch.as_tensor(
                simulate(SimParams.from_unit(z.numpy()), size, seed=noise.seed + 99)
            )

    class Wrong(torch.nn.Module):
        def forward(self, z, noise, size):
            return torch.as_tensor(simulate(SimParams(pore_distance=0.2), size, seed=noise.seed))

    good = texture_test(SimAsG(), n=4, size=48, seed=1)
    bad = texture_test(Wrong(), n=4, size=48, seed=1)
    assert not bad["passes"] and not bad["maps_pass"]
    assert bad["shading_G_vs_sim"] > 3 * good["shading_G_vs_sim"]
    assert good["shading_G_vs_sim"] < 2 * good["shading_sim_vs_sim"]


def test_generator_with_the_simulators_trails_is_the_simulator_in_distribution(tiny_generator):
    """With trails="simulator" only G's noise differs from the simulator's: the map statistics
    agree (mean and std over seeds within a few standard errors)."""
    G, _ = tiny_generator
    Gs = Generator(G.edge_model, trails="simulator")
    p = SimParams(pore_distance=0.08, orient_u=0.6, orient_v=0.5, continuation=0.8)
    with torch.no_grad():
        g = np.array(
            [
                [float(m.mean()), float(m.std())]
                for m in (Gs(torch.tensor(p.to_unit()), GeneratorNoise(s), 64) for s in range(8))
            ]
        )
    sim = np.array([[m.mean(), m.std()] for m in (simulate(p, 64, seed=100 + s) for s in range(8))])
    se = np.sqrt(g.var(0) / 8 + sim.var(0) / 8)
    assert (np.abs(g.mean(0) - sim.mean(0)) < 4 * se + 1e-3).all()


def test_generator_maps_shape_and_depth_scale(tiny_generator):
    G, _ = tiny_generator
    with torch.no_grad():
        h = G(torch.tensor(SimParams().to_unit()), GeneratorNoise(0), 64)
        ref = simulate(SimParams(), 64, seed=0)
    assert h.shape == (64, 64) and torch.isfinite(h).all()
    assert 0.5 < float(h.std()) / float(ref.std()) < 2.0
    assert isinstance(G.edge_model, EdgeModel)
