"""LeGO's held-out evaluation (`runs/lego/evaluate.py`) on cases whose every metric is known in
closed form: a constant offset (which displacement transfer reproduces exactly) and a style that
exaggerates the expression, with stand-in networks whose outputs are exact by construction."""

import itertools

import pytest
import torch

from drlab.framework.faces.builtin import builtin_face
from drlab.runs.lego.evaluate import METHODS, METRICS, evaluate_style, heldout_codes
from drlab.runs.lego.styles import Style

OFFSET = torch.tensor([0.0, 0.03, 0.04])  # |OFFSET| = 0.05


def _net(fm, extra):
    """A stand-in D(x; z_s, z_e) = the face model's mesh + extra(V, B, P): (b, N, 3)."""

    def net(x, B, P):
        V = fm.vertices(B, P)
        return V + extra(V, B, P)

    return net


@pytest.fixture(scope="module")
def case():
    fm = builtin_face(10)
    ids, expr = heldout_codes(fm, 3, 2, seed=5)
    g = torch.Generator().manual_seed(0)
    beta_ex = torch.randn(fm.n_shape, generator=g)
    return fm, ids, expr, beta_ex


def test_constant_offset_style_gives_the_known_metrics(case):
    """Style V + c. Transfer (M_T - M_I = c) and a D_T = D_S + c are exact: 0 on every metric;
    `source` misses by |c| everywhere and keeps the expressions exactly; the modulation stand-in
    D_S + 2c misses by |c| with the expressions kept; no method flips a face."""
    fm, ids, expr, beta_ex = case
    style = Style("offset", lambda fm, V, b, p: V + OFFSET, "additive")
    MI = fm.vertices(beta_ex)
    MT = style.apply(fm, beta_ex)
    ds = _net(fm, lambda V, B, P: torch.zeros_like(V))
    dt = _net(fm, lambda V, B, P: OFFSET.expand_as(V))
    mod = _net(fm, lambda V, B, P: 2 * OFFSET.expand_as(V))
    held, extra, first = evaluate_style(fm, style, ds, dt, mod, MI, MT, ids, expr, n_si=2)
    assert held["cases"] == 3 * (1 + 2)
    assert set(held) == {"cases", *METHODS} and all(set(held[m]) == set(METRICS) for m in METHODS)
    c = float(OFFSET.norm())
    want = {
        "lego": (0.0, 0.0),
        "displacement_transfer": (0.0, 0.0),
        "modulation": (c, 0.0),
        "source": (c, 0.0),
    }
    for m, (style_err, expr_err) in want.items():
        assert held[m]["style_error"] == pytest.approx(style_err, abs=1e-6), m
        assert held[m]["expression_error"] == pytest.approx(expr_err, abs=1e-6), m
        assert held[m]["flipped_faces"] == 0.0, m
    # the raw networks: D_T(z) itself is the ground truth here, D_S(z) the unstylised face
    assert extra["lego_network"]["style_error"] == pytest.approx(0.0, abs=1e-6)
    assert extra["source_network"]["style_error"] == pytest.approx(c, abs=1e-6)
    # case 0's meshes: the first held-out identity, neutral
    assert torch.allclose(first["source"], fm.vertices(ids[0]), atol=1e-6)
    assert torch.allclose(first["displacement_transfer"], fm.vertices(ids[0]) + OFFSET, atol=1e-6)


def test_an_expression_style_is_scored_by_the_expression_error(case):
    """Style V + 0.5 (V - V(beta, 0)): it leaves neutral faces alone and exaggerates every
    expression by half. Every method that adds a fixed mesh (transfer: M_T - M_I = 0 at the
    neutral exemplar; source) has style error 0 and an expression error equal to the mean
    length of half the expression displacement; flipping the expression's sign in D_T doubles
    what it misses."""
    fm, ids, expr, beta_ex = case

    def exaggerate(fm, V, b, p):
        return V + 0.5 * (V - fm.vertices(b, torch.zeros_like(p)))

    style = Style("exaggerate", exaggerate, "expression")
    MI = fm.vertices(beta_ex)
    MT = style.apply(fm, beta_ex)
    assert torch.allclose(MT, MI)  # neutral exemplar: nothing to transfer
    ds = _net(fm, lambda V, B, P: torch.zeros_like(V))
    # D_T that moves every expression the wrong way by half
    dt = _net(fm, lambda V, B, P: -0.5 * (V - fm.vertices(B, torch.zeros_like(P))))
    held, _, _ = evaluate_style(fm, style, ds, dt, ds, MI, MT, ids, expr, n_si=1)
    Bx = ids.repeat_interleave(len(expr), 0)
    Px = expr.repeat(len(ids), 1)
    half = (0.5 * (fm.vertices(Bx, Px) - fm.vertices(Bx, torch.zeros_like(Px)))).norm(dim=-1)
    want = float(half.mean())
    assert want > 1e-3
    for m in ("displacement_transfer", "modulation", "source"):
        assert held[m]["style_error"] == pytest.approx(0.0, abs=1e-6), m
        assert held[m]["expression_error"] == pytest.approx(want, rel=1e-4), m
    assert held["lego"]["style_error"] == pytest.approx(0.0, abs=1e-6)
    assert held["lego"]["expression_error"] == pytest.approx(2 * want, rel=1e-4)


def test_every_identity_is_scored_under_every_expression(case):
    """The expressed cases are the full product identities x expressions: a style whose
    expression gain depends on the identity (gain beta_0^2) makes `source`'s expression error
    the mean over that product of gain_i * |E psi_j| per vertex, which pairing the codes any
    other way changes."""
    fm, ids, expr, beta_ex = case

    def gain(b):
        return (b[..., :1] ** 2)[..., None]  # (..., 1, 1)

    def style_fn(fm, V, b, p):
        return V + gain(b) * (V - fm.vertices(b, torch.zeros_like(p)))

    style = Style("gain", style_fn, "expression")
    MI = fm.vertices(beta_ex)
    ds = _net(fm, lambda V, B, P: torch.zeros_like(V))
    held, _, _ = evaluate_style(fm, style, ds, ds, ds, MI, MI, ids, expr, n_si=1)
    per_case = [
        float((gain(b) * (fm.vertices(b, p) - fm.vertices(b))).norm(dim=-1).mean())
        for b, p in itertools.product(ids, expr)
    ]
    assert max(per_case) > 3 * min(per_case)  # the pairing matters on these codes
    want = sum(per_case) / len(per_case)
    assert held["source"]["expression_error"] == pytest.approx(want, rel=1e-4)


def test_the_penetration_metric_watches_the_eyes_and_both_lips(case):
    """`penetrations` counts the vertices of the eye and mouth regions: exactly the vertices
    labelled eyes, upper_lip or lower_lip."""
    from drlab.runs.lego.evaluate import eye_mouth_vertices

    fm = case[0]
    names = [fm.label_names[int(i)] for i in fm.labels]
    want = {i for i, n in enumerate(names) if n in ("eyes", "upper_lip", "lower_lip")}
    got = eye_mouth_vertices(fm).tolist()
    assert len(got) == len(set(got)) and set(got) == want
    assert {names[i] for i in got} == {"eyes", "upper_lip", "lower_lip"}


def test_the_modulation_baseline_is_exact_on_its_own_functional_form():
    """`fit_modulation` from one exemplar D(z) + m(x) * d_id(z) with m(x) = [phi(x); 1] M^T
    (a random M) reproduces it to 1 % of the modulation's size at the default ridge (measured
    5.6e-6 against 3.4e-3; a ridge 193x stronger, the normal matrix's trace instead of its mean
    diagonal, left 1.6e-4), and `Modulation` at another code is
    D_S(z) + m(x) * (D_S(z) - D_S(0, z_e))."""
    from drlab.runs.lego.baselines import Modulation, fit_modulation
    from drlab.runs.lego.deformation import DeformConfig, least_squares_init, make_network

    fm = builtin_face(10)
    with torch.random.fork_rng():  # the network's initial weights, the same in any test order
        torch.manual_seed(0)
        ds = make_network(fm, DeformConfig(width=64, rank=8, rbf_centres=128))
    least_squares_init(ds, fm, n_samples=2000)
    x = fm.template
    g = torch.Generator().manual_seed(0)

    def parts(zs, ze):
        d = ds.displacement(x, zs[None], ze[None])[0]
        return d, d - ds.displacement(x, torch.zeros_like(zs)[None], ze[None])[0]

    with torch.no_grad():
        zs, ze = torch.randn(fm.n_shape, generator=g), 0.5 * torch.randn(fm.n_expr, generator=g)
        d, d_id = parts(zs, ze)
        phi = ds.base_features(x)
        M = 0.5 * torch.randn(3, phi.shape[1], generator=g) / phi.shape[1] ** 0.5
        style = (phi @ M.T) * d_id
        size = float(style.norm(dim=-1).mean())
        assert size > 1e-3
        mod = fit_modulation(ds, x, zs, ze, x + d + style)
        err = float((mod(x, zs, ze)[0] - (x + d + style)).norm(dim=-1).mean())
        assert err < 1e-2 * size, (err, size)
        zs2, ze2 = torch.randn(fm.n_shape, generator=g), 0.5 * torch.randn(fm.n_expr, generator=g)
        d2, d_id2 = parts(zs2, ze2)
        out = Modulation(ds, M)(x, zs2, ze2)[0]
        assert torch.allclose(out, x + d2 + (phi @ M.T) * d_id2, atol=1e-6)


def test_lego_samples_identities_and_expressions_at_their_own_scales():
    """`train.sample_codes` (the codes every D_T step draws): identities beta ~ N(0, zs^2) and
    expressions psi ~ N(0, ze^2), jaw_open and eye_close one-sided |N(0, ze^2)|; 4,000 draws
    give each scale within 3 % (the sample std's spread is ~0.2 %)."""
    from drlab.runs.lego.train import sample_codes

    fm = builtin_face(10)
    beta, psi = sample_codes(fm, torch.Generator().manual_seed(0), 4000, 0.8, 0.5)
    assert beta.shape == (4000, fm.n_shape) and psi.shape == (4000, fm.n_expr)
    assert float(beta.std()) == pytest.approx(0.8, rel=0.03)
    one = [fm.expression_index(n) for n in ("jaw_open", "eye_close")]
    two = [k for k in range(fm.n_expr) if k not in one]
    assert float(psi[:, two].std()) == pytest.approx(0.5, rel=0.03)
    assert bool((psi[:, one] >= 0).all())
    # |N(0, s^2)| has mean s sqrt(2 / pi) and root mean square s
    assert float(psi[:, one].square().mean().sqrt()) == pytest.approx(0.5, rel=0.03)
