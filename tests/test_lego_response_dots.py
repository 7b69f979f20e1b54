"""The render terms' block dot products from the filter responses (`runs/lego/response_dots.py`,
two Dr.Jit kernels) against the torch path they replace (`losses._RenderTermDots` over the unit
CReLU embeddings, which passes a float64 gradcheck), and against central finite differences."""

import pytest
import torch
from test_lego_losses import _renders  # random unit normals and masks

from drlab.framework.render import backend
from drlab.runs.lego import losses as L
from drlab.runs.lego import response_dots as R


@pytest.fixture(scope="module", autouse=True)
def _variant():
    backend.init()  # the kernels need a JIT variant (the torch path runs without one)


def _meshes(n_views=3, h=16, near=1e-3, seed=0):
    """Five meshes' renders (T, I, S, X, Z), X `near` away from T, the others far, plus a view
    of a second resolution."""
    base = _renders(100 * seed, n=n_views, h=h)
    meshes = []
    for s in range(5):
        noise = _renders(100 * seed + 1 + s, n=n_views, h=h)
        k = {0: 0.0, 3: near}.get(s, 0.5)
        m = [{p: base[i][p] + k * noise[i][p] for p in base[i]} for i in range(n_views)]
        m += [{p: v[:8, :8] for p, v in m[0].items()}]  # a second resolution
        meshes.append(m)
    return meshes


def _leaves(meshes, grad):
    return [
        [{p: t.clone().requires_grad_(gr) for p, t in r.items()} for r in m]
        for m, gr in zip(meshes, grad)
    ]


def _both(E, meshes, grad=(False, False, False, True, True), split=3):
    """(fused rows, torch rows, the differentiable images of each): the first `split` meshes
    embedded in one batch, the rest in another, as a LeGO step does."""
    out = []
    for fused in (True, False):
        ms = _leaves(meshes, grad)
        es = E.many(ms[:split]) + (E.many(ms[split:]) if ms[split:] else [])
        if fused:
            assert L._response_plan(es) is not None  # the kernels, not the fallback, ran
            q = L.render_term_dots(*es)
        else:
            q = L._RenderTermDots.apply(es[0], *(e.flat for e in es))
        imgs = [t for m in ms for r in m for t in r.values() if t.requires_grad]
        out.append((q, imgs))
    return out


def _rel(a, b):
    return float((a - b).detach().norm() / b.detach().norm().clamp_min(1e-30))


# the kernel reduces 8 consecutive entries per thread where a block's size allows, else 4, 2 or
# 1: h 10 with 3 channels gives blocks of 300 (4) and 75 (1) entries, beside the 8 x 8 view's
@pytest.mark.parametrize("channels,h", [(4, 16), (3, 16), (3, 10)])
def test_fused_rows_and_gradients_equal_the_torch_path(channels, h):
    """Rows to 1e-6 relative and image gradients to 1e-5, for a loss that reads every row (the
    three render terms, nearly equal meshes as late in a fit, blocks of two sizes)."""
    E = L.GeometricEmbedding(levels=2, channels=channels, seed=1)
    (qf, imf), (qt, imt) = _both(E, _meshes(h=h))
    assert qf.shape == qt.shape == (7, 2 * 3 + 2)
    assert _rel(qf, qt) < 1e-6, _rel(qf, qt)
    assert float(qf[0].max()) < 1e-4 < float(qf[2].min())  # |X - T|^2 is small: X is near T
    w = torch.linspace(0.5, 1.5, qf.numel()).view_as(qf)
    for q, imgs in ((qf, imf), (qt, imt)):
        loss = L.geo_from_dots(q) + L.in_from_dots(q) + L.across_from_dots(q) + (w * q).sum()
        loss.backward()
    ga = torch.cat([t.grad.flatten() for t in imf])
    gb = torch.cat([t.grad.flatten() for t in imt])
    assert float(gb.norm()) > 0 and _rel(ga, gb) < 1e-5, _rel(ga, gb)


def test_every_mesh_differentiable_and_shared_rows():
    """Gradients for all five meshes (each difference's both ends), in one batch, and with one
    embedding passed as two meshes (T = I): the kernels' extra rows and summed row gradients."""
    E = L.GeometricEmbedding(levels=2, channels=4, seed=2)
    meshes = _meshes(seed=4)
    (qf, imf), (qt, imt) = _both(E, meshes, grad=(True,) * 5, split=5)
    w = torch.linspace(-1.0, 1.0, qf.numel()).view_as(qf)
    (w * qf).sum().backward()
    (w * qt).sum().backward()
    ga = torch.cat([t.grad.flatten() for t in imf])
    gb = torch.cat([t.grad.flatten() for t in imt])
    assert _rel(ga, gb) < 1e-5, _rel(ga, gb)
    # T and I the same embedding
    ms = _leaves(meshes, (True, False, False, True, True))
    eT, eS, eX, eZ = E.many([ms[0], ms[2], ms[3], ms[4]])
    qf = L.render_term_dots(eT, eT, eS, eX, eZ)
    qt = L._RenderTermDots.apply(eT, eT.flat, eT.flat, eS.flat, eX.flat, eZ.flat)
    assert _rel(qf, qt) < 1e-6
    gf = torch.autograd.grad(
        (w * qf).sum(), [t for r in ms[0] for t in r.values()], retain_graph=True
    )
    gt = torch.autograd.grad((w * qt).sum(), [t for r in ms[0] for t in r.values()])
    assert _rel(torch.cat([x.flatten() for x in gf]), torch.cat([x.flatten() for x in gt])) < 1e-5


def test_blank_block_stays_finite():
    """A view that sees nothing (all responses 0: the norm clamp) gives finite rows and
    gradients, equal to the torch path's."""
    E = L.GeometricEmbedding(levels=1, channels=4, seed=3)
    meshes = _meshes(seed=5)
    for m in meshes:
        m[1] = {p: torch.zeros_like(v) for p, v in m[1].items()}
    (qf, imf), (qt, imt) = _both(E, meshes)
    assert torch.isfinite(qf).all() and _rel(qf, qt) < 1e-6
    qf.sum().backward()
    qt.sum().backward()
    ga = torch.cat([t.grad.flatten() for t in imf])
    gb = torch.cat([t.grad.flatten() for t in imt])
    assert torch.isfinite(ga).all() and _rel(ga, gb) < 1e-5


def test_gradient_slope_matches_central_differences():
    """A directional derivative of a weighted sum of the rows in the responses of X and Z:
    AD / FD slope within 1 % (float32, step 1e-3 of the responses' scale)."""
    g = torch.Generator().manual_seed(7)
    V, n = 3, 40
    levels = ((V, n),)
    ys = [torch.randn(5 * V, n, generator=g)]
    ys[0][3 * V :] = ys[0][:V].repeat(2, 1) + 0.05 * ys[0][3 * V :]  # X and Z near T
    plan = (((0, 0), (0, 1), (0, 2), (0, 3), (0, 4)), levels, L._DIFFS, L._PAIRS)
    w = torch.randn(7, V, generator=g)
    d = torch.zeros_like(ys[0])
    d[3 * V :] = torch.randn(2 * V, n, generator=g)
    y = ys[0].clone().requires_grad_(True)
    (w * R.ResponseDots.apply(plan, y)).sum().backward()
    ad = float((y.grad * d).sum())
    eps = 1e-3
    f = lambda t: float((w.double() * R.ResponseDots.apply(plan, t).double()).sum())  # noqa: E731
    fd = (f(ys[0] + eps * d) - f(ys[0] - eps * d)) / (2 * eps)
    assert abs(ad) > 1e-3 and abs(ad / fd - 1) < 1e-2, (ad, fd)


def test_extra_pairs_link_every_coupled_difference():
    """For LeGO's differences, the backward of X and Z needs exactly the rows (Z-S).(S-I) and
    (Z-T).(T-I) beyond the seven; every mesh's needs can be met."""
    assert set(R.extra_pairs(L._DIFFS, L._PAIRS, [3, 4])) == {(2, 3), (1, 4)}
    for m in range(5):
        R.extra_pairs(L._DIFFS, L._PAIRS, [m])


def test_without_a_jit_variant_the_torch_path_runs(monkeypatch):
    """`available` says no (and `render_term_dots` falls back) for tensors the variant's
    device does not hold, or for float64."""
    assert R.available([torch.zeros(3)])
    assert not R.available([torch.zeros(3, dtype=torch.float64)])
    import mitsuba as mi

    monkeypatch.setattr(mi, "variant", lambda: "scalar_rgb")
    assert not R.available([torch.zeros(3)])
    E = L.GeometricEmbedding(levels=1, channels=4, seed=0)
    es = E.many(_meshes()[:5])
    assert L._response_plan(es) is None and L.render_term_dots(*es).shape == (7, 4)
