"""Deformation networks: identity at init, closed-form D_S fit, cache reuse, styles."""

import torch

from drlab.framework.faces.builtin import builtin_face
from drlab.runs.lego.deformation import (
    DeformConfig,
    HyperSiren,
    PretrainConfig,
    barycentric_samples,
    blend,
    least_squares_init,
    load_or_pretrain_source,
    source_error,
)
from drlab.runs.lego.styles import BUILTIN, STYLES, get_style

SMALL = DeformConfig(width=32, hidden_layers=1, shape_code=8, expr_code=8, hyper_hidden=16)


def test_untrained_network_is_identity_and_batched():
    net = HyperSiren(5, 3, SMALL)
    x = torch.rand(20, 3)
    out = net(x, torch.randn(4, 5), torch.randn(4, 3))
    assert out.shape == (4, 20, 3)
    assert torch.allclose(out, x.expand(4, -1, -1))


def test_barycentric_blend_is_on_the_triangles():
    fm = builtin_face(10)
    fi, lam = barycentric_samples(fm.faces, 100, torch.Generator().manual_seed(0))
    assert torch.all(lam >= 0) and torch.allclose(lam.sum(1), torch.ones(100))
    p = blend(fm.template, fm.faces, fi, lam)
    tri = fm.template[fm.faces[fi]]
    assert torch.allclose(p, (tri * lam[:, :, None]).sum(1))
    # the face model is linear per triangle: blending deformed vertices = deforming the blend
    beta = torch.randn(fm.n_shape)
    V = fm.vertices(beta)
    assert torch.allclose(
        blend(V, fm.faces, fi, lam),
        blend(fm.template, fm.faces, fi, lam) + blend(V - fm.template, fm.faces, fi, lam),
        atol=1e-6,
    )


def test_least_squares_init_fits_face_model_far_better_than_identity():
    fm = builtin_face(10)
    net = HyperSiren(fm.n_shape, fm.n_expr, DeformConfig(width=64, hidden_layers=1))
    before = source_error(net, fm)
    least_squares_init(net, fm, n_samples=2000)
    after = source_error(net, fm)
    assert after < 0.35 * before, (before, after)
    # linear in the code: D(2z) - x == 2 (D(z) - x) for the closed-form network
    z, e = torch.randn(fm.n_shape), torch.zeros(fm.n_expr)
    d1 = net(fm.template, z, e)[0] - fm.template
    d2 = net(fm.template, 2 * z, e)[0] - fm.template
    assert torch.allclose(d2, 2 * d1, atol=1e-5)


def test_source_cache_is_reused(tmp_path):
    fm = builtin_face(10)
    pcfg = PretrainConfig(steps=2, max_seconds=30, batch=2, points=64)
    net1, info1 = load_or_pretrain_source(fm, SMALL, pcfg, log=None, directory=tmp_path)
    assert not info1["cached"] and len(list(tmp_path.glob("lego_ds_*.pt"))) == 1
    net2, info2 = load_or_pretrain_source(fm, SMALL, pcfg, log=None, directory=tmp_path)
    assert info2["cached"]
    x = fm.template[:50]
    z, e = torch.randn(2, fm.n_shape), torch.randn(2, fm.n_expr)
    assert torch.equal(net1(x, z, e), net2(x, z, e))
    # another config -> another cache entry
    load_or_pretrain_source(
        fm,
        SMALL,
        PretrainConfig(steps=1, max_seconds=30, batch=2, points=64),
        log=None,
        directory=tmp_path,
    )
    assert len(list(tmp_path.glob("lego_ds_*.pt"))) == 2


def test_builtin_styles_are_identity_dependent_and_keep_expressions():
    fm = builtin_face(10)
    assert len(BUILTIN) >= 3
    g = torch.Generator().manual_seed(0)
    b1, b2 = torch.randn(fm.n_shape, generator=g), torch.randn(fm.n_shape, generator=g)
    psi = fm.expression(jaw_open=0.5)
    for name in BUILTIN:
        st = get_style(name)
        d1 = st.apply(fm, b1) - fm.vertices(b1)
        d2 = st.apply(fm, b2) - fm.vertices(b2)
        assert float(d1.norm(dim=-1).max()) > 1e-3, name
        # displacement transfer is wrong for another identity
        assert float((d1 - d2).norm(dim=-1).max()) > 1e-3, name
        # relative-to-mean styles do not change the expression displacement
        gt = st.apply(fm, b1, psi) - st.apply(fm, b1)
        assert torch.allclose(gt, fm.vertices(b1, psi) - fm.vertices(b1), atol=1e-5), name
        # the mean face is a fixed point
        assert torch.allclose(st.apply(fm, torch.zeros(fm.n_shape)), fm.template, atol=1e-6), name
    assert "big_nose" in STYLES


def test_modulation_is_code_independent_and_generalises_from_one_exemplar():
    """The closed-form style modulation (fitted on ONE exemplar pair) stylises a far identity
    much better than displacement transfer for a relative-to-mean style, and leaves the mean face
    (zero identity code) unchanged whatever the expression."""
    from drlab.runs.lego.deformation import init_modulation

    fm = builtin_face(10)
    net = HyperSiren(fm.n_shape, fm.n_expr, DeformConfig(width=128, hidden_layers=1))
    least_squares_init(net, fm, n_samples=2000)
    g = torch.Generator().manual_seed(0)
    b_ex, b_far = torch.randn(fm.n_shape, generator=g), -2 * torch.randn(fm.n_shape, generator=g)
    z0 = torch.zeros(fm.n_expr)
    st = get_style("caricature")
    MI, MT = fm.vertices(b_ex), st.apply(fm, b_ex)
    src = net(fm.template, b_far, z0)[0]
    init_modulation(net, fm, b_ex, z0, MT)
    assert float(net.mod_w.detach().abs().sum()) > 0 and net.modulated()
    out = net(fm.template, b_far, z0)[0]
    gt = st.apply(fm, b_far)
    err = float((out - gt).detach().norm(dim=-1).mean())
    transfer = float((fm.vertices(b_far) + MT - MI - gt).norm(dim=-1).mean())
    source = float((src - gt).detach().norm(dim=-1).mean())
    assert err < 0.5 * min(transfer, source), (err, transfer, source)
    # identity part is zero at the mean face: modulation changes nothing there
    psi = fm.expression(jaw_open=0.5)
    with torch.no_grad():
        unmod = (
            net._displacement(fm.template[None], torch.zeros(1, fm.n_shape), psi[None])[0]
            + fm.template
        )
    assert torch.allclose(net(fm.template, torch.zeros(fm.n_shape), psi)[0], unmod, atol=1e-6)
