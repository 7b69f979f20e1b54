"""Deformation networks and the style zoo: identity at init, closed-form D_S start, training
determinism and caching, code fits, and styles that operate on each face's own geometry."""

import math

import pytest
import torch

from drlab.framework.faces.builtin import builtin_face
from drlab.runs.lego.deformation import (
    DeformConfig,
    HyperSiren,
    PretrainConfig,
    _hidden_by_convolution,
    add_vertex_bias,
    anchor_output_head,
    bake_anchor,
    bake_vertex_bias,
    barycentric_samples,
    blend,
    fine_tune_copy,
    fit_code,
    hyper_parameters,
    least_squares_init,
    load_or_pretrain_source,
    make_network,
    parameter_digest,
    pretrain_source,
    same_hidden_layers,
    source_error,
)
from drlab.runs.lego.styles import EXTRAS, STYLES, ZOO, get_style

SMALL = DeformConfig(width=32, rank=4, shape_code=8, expr_code=8, hyper_hidden=16, rbf_centres=32)
TINY_PRE = PretrainConfig(steps=3, batch=2, points=64, ls_samples=500)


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


def test_least_squares_start_and_adam_make_hidden_layers_code_dependent():
    fm = builtin_face(10)
    net = make_network(fm, DeformConfig(width=64, rank=8, rbf_centres=128))
    before = source_error(net, fm)
    least_squares_init(net, fm, n_samples=2000)
    after = source_error(net, fm)
    assert after < 0.35 * before, (before, after)
    # the closed-form start is linear in the code (hidden heads at zero) ...
    z, e = torch.randn(fm.n_shape), torch.zeros(fm.n_expr)
    d1 = net(fm.template, z, e)[0] - fm.template
    d2 = net(fm.template, 2 * z, e)[0] - fm.template
    assert torch.allclose(d2, 2 * d1, atol=1e-5)
    # ... and Adam training moves every head: the hidden SIREN layers then depend on the code
    trained, info = pretrain_source(fm, DeformConfig(width=64, rank=8, rbf_centres=128), TINY_PRE)
    assert info["hidden_head_max"] > 0
    w0 = trained.siren_weights(torch.zeros(1, fm.n_shape), torch.zeros(1, fm.n_expr))[0][0]
    w1 = trained.siren_weights(torch.ones(1, fm.n_shape), torch.zeros(1, fm.n_expr))[0][0]
    assert float((w1 - w0).detach().abs().max()) > 0


def test_training_is_deterministic_and_cached(tmp_path):
    fm = builtin_face(10)
    a, _ = pretrain_source(fm, SMALL, TINY_PRE)
    b, _ = pretrain_source(fm, SMALL, TINY_PRE)
    assert parameter_digest(a) == parameter_digest(b)
    net1, info1 = load_or_pretrain_source(fm, SMALL, TINY_PRE, log=None, directory=tmp_path)
    assert not info1["cached"] and len(list(tmp_path.glob("lego_ds_*.pt"))) == 1
    assert parameter_digest(net1) == parameter_digest(a)
    net2, info2 = load_or_pretrain_source(fm, SMALL, TINY_PRE, log=None, directory=tmp_path)
    assert info2["cached"] and parameter_digest(net2) == parameter_digest(net1)
    other = PretrainConfig(steps=2, batch=2, points=64, ls_samples=500)
    load_or_pretrain_source(fm, SMALL, other, log=None, directory=tmp_path)
    assert len(list(tmp_path.glob("lego_ds_*.pt"))) == 2


def test_fine_tuned_subset_is_the_code_dependent_hypernetwork():
    net = HyperSiren(5, 3, SMALL)
    dt = fine_tune_copy(net)
    names = {n for n, p in dt.named_parameters() if p.requires_grad}
    assert names and not any(n.startswith("base_") for n in names)
    assert {id(p) for p in hyper_parameters(dt)} == {
        id(p) for p in dt.parameters() if p.requires_grad
    }


def test_fit_code_recovers_a_face_model_code():
    fm = builtin_face(10)
    net = make_network(fm, DeformConfig(width=64, rank=8, rbf_centres=128))
    least_squares_init(net, fm, n_samples=2000)
    beta = torch.randn(fm.n_shape, generator=torch.Generator().manual_seed(3))
    psi = fm.expression(jaw_open=0.4)
    V = fm.vertices(beta, psi)
    zs, ze = fit_code(net, fm, V, steps=20)
    with torch.no_grad():
        err = float((net(fm.template, zs, ze)[0] - V).norm(dim=-1).mean())
    assert err < 1.5 * source_error(net, fm, expr_scale=0.2) + 1e-4


# ------------------------------------------------------------------------------------ styles


def _rot(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_zoo_styles_act_on_each_face_itself():
    """Every kind of the paper's list is in the zoo; each recipe changes the face, differently
    for another identity (so displacement transfer is not exact), and measures everything on
    the face it edits: moving and turning the face moves and turns the result (translation and
    rotation equivariance), whatever the identity and expression. A recipe reading template
    coordinates or the code instead of the face would fail."""
    kinds = [STYLES[n].kind for n in ZOO]
    assert len(ZOO) >= 8
    for k, n in (("additive", 2), ("removal", 2), ("proportion", 2), ("expression", 1)):
        assert kinds.count(k) >= n, k
    assert "mean-relative" in kinds and set(EXTRAS) >= {"nose_chin", "babyface"}
    fm = builtin_face(16)
    g = torch.Generator().manual_seed(1)
    b1, b2 = torch.randn(fm.n_shape, generator=g), torch.randn(fm.n_shape, generator=g)
    psi = fm.expression(jaw_open=0.4, smile=0.5)
    V1, V2 = fm.vertices(b1, psi), fm.vertices(b2, psi)
    R, t = _rot(0.3), torch.tensor([0.2, -0.1, 0.05])
    for name in ZOO:
        st = get_style(name)
        if st.modulation_form:
            continue  # mean-relative: defined through the codes (test below)
        out1 = st.apply_vertices(fm, V1)
        d1, d2 = out1 - V1, st.apply_vertices(fm, V2) - V2
        assert torch.isfinite(d1).all() and float(d1.norm(dim=-1).max()) > 0.01, name
        assert float((d1 - d2).norm(dim=-1).max()) > 1e-3, name
        moved = st.apply_vertices(fm, V1 @ R.T + t)
        assert torch.allclose(moved, out1 @ R.T + t, atol=2e-4), name


def test_mean_relative_styles_fix_the_mean_face():
    """A mean-relative style exaggerates an identity relative to the mean face OF THE SAME
    EXPRESSION: the mean face under any expression is left as it is, and an identity's style
    displacement is the same at every expression (the expression itself is not exaggerated;
    the face model is linear in beta and psi)."""
    fm = builtin_face(10)
    g = torch.Generator().manual_seed(3)
    beta = torch.randn(fm.n_shape, generator=g)
    zero = torch.zeros(fm.n_expr)
    psi = fm.expression(jaw_open=0.5, smile=0.8)
    for name in ("caricature", "nose_chin", "babyface"):
        st = get_style(name)
        assert st.modulation_form
        assert torch.allclose(st.apply(fm, torch.zeros(fm.n_shape)), fm.template, atol=1e-6)
        mean_x = fm.vertices(torch.zeros(fm.n_shape), psi)
        assert torch.allclose(st.apply(fm, torch.zeros(fm.n_shape), psi), mean_x, atol=1e-6)
        d0 = st.apply(fm, beta, zero) - fm.vertices(beta, zero)
        dx = st.apply(fm, beta, psi) - fm.vertices(beta, psi)
        assert float(d0.norm(dim=-1).max()) > 0.01, name
        assert torch.allclose(dx, d0, atol=1e-5), (name, float((dx - d0).abs().max()))


def test_big_nose_enlarges_the_nose_in_place():
    """big_nose scales the nose region about the identity's own (weighted) nose centroid c:
    V + (s - 1) w (V - c) with c = sum w V / sum w, so its displacements sum to zero exactly
    (the nose grows where it is; about the head's centroid it would slide forward off the
    face), and the result is equivariant under moving and turning the face."""
    fm = builtin_face(16)
    g = torch.Generator().manual_seed(2)
    V = fm.vertices(torch.randn(fm.n_shape, generator=g), fm.expression(smile=0.5))
    st = get_style("big_nose")
    d = st.apply_vertices(fm, V) - V
    size = float(d.norm(dim=-1).sum())
    assert float(d.norm(dim=-1).max()) > 0.01
    assert float(d.sum(0).norm()) < 1e-5 * size, (d.sum(0), size)
    R, t = _rot(0.3), torch.tensor([0.2, -0.1, 0.05])
    moved = st.apply_vertices(fm, V @ R.T + t)
    assert torch.allclose(moved, (V + d) @ R.T + t, atol=2e-4)


def test_every_vertex_rbf_and_its_memo_follow_the_centres():
    fm = builtin_face()
    cfg = DeformConfig(width=16, rank=4, shape_code=8, expr_code=8, hyper_hidden=16, rbf_centres=-1)
    net = make_network(fm, cfg)
    assert net.centres.shape == (fm.n_vertices, 3)
    x = fm.template
    r = net.rbf(x)
    assert torch.allclose(r.diagonal(), torch.ones(fm.n_vertices))  # centre k = vertex k
    other = make_network(fm, cfg)
    with torch.no_grad():
        other.centres.mul_(1.5)  # a different network's centres
    net.load_state_dict(other.state_dict())  # copies into the buffer in place
    d2 = (x[:, None] - net.centres[None]).square().sum(-1)
    assert torch.allclose(net.rbf(x), torch.exp(-0.5 * d2 / cfg.rbf_sigma**2))


def test_param_groups_split_shared_and_code_dependent():
    from drlab.runs.lego.train import param_groups

    fm = builtin_face()
    net = fine_tune_copy(make_network(fm, SMALL), "output_head")
    params = [p for p in net.parameters() if p.requires_grad]
    groups = param_groups(net, params, 0.1)
    last = net.heads[len(net.shapes) - 1]
    assert [g["scale"] for g in groups] == [1.0, 0.1]
    assert groups[0]["params"] == [last.bias] and groups[1]["params"] == [last.weight]


def test_anchored_head_learns_nothing_code_dependent_at_the_exemplar():
    """code_anchor: any change of the head's weights leaves D_T(z_ex) at D_S(z_ex) (only the
    shared bias moves it) but changes other codes; baking keeps every output and drops the
    anchor, so the saved state is a plain HyperSiren."""
    g = torch.Generator().manual_seed(3)
    net = HyperSiren(5, 3, SMALL, centres=torch.randn(32, 3, generator=g) * 0.1)
    with torch.no_grad():
        for p in net.parameters():
            p += 0.01 * torch.randn(p.shape, generator=g)
    zs_ex, ze_ex = torch.randn(5, generator=g), torch.randn(3, generator=g)
    dt = anchor_output_head(fine_tune_copy(net, "output_head"), zs_ex, ze_ex)
    head = dt.heads[len(dt.shapes) - 1]
    x = torch.randn(40, 3, generator=g) * 0.1
    with torch.no_grad():
        head.weight += 0.1 * torch.randn(head.weight.shape, generator=g)
        assert torch.allclose(dt(x, zs_ex, ze_ex), net(x, zs_ex, ze_ex), atol=1e-5)
        zs, ze = torch.randn(4, 5, generator=g), torch.randn(4, 3, generator=g)
        before = dt(x, zs, ze)
        assert (before - net(x, zs, ze)).abs().max() > 1e-2
        head.bias[:3] += 0.5  # a shared change reaches the exemplar too
        moved = dt(x, zs_ex, ze_ex)
        assert (moved - net(x, zs_ex, ze_ex)).abs().max() > 1e-2
        before = dt(x, zs, ze)
        bake_anchor(dt)
        assert dt.anchor is None
        assert torch.allclose(dt(x, zs, ze), before, atol=1e-5)
        assert torch.allclose(dt(x, zs_ex, ze_ex), moved, atol=1e-5)
        fresh = HyperSiren(5, 3, SMALL, centres=net.centres)
        fresh.load_state_dict(dt.state_dict())
        assert torch.allclose(fresh(x, zs, ze), before, atol=1e-5)


def test_vertex_space_shared_bias_moves_each_centre_by_delta_and_bakes_exactly():
    """shared_space=vertex: delta moves D_T at every RBF centre by exactly delta for every code
    (it is the shared bias's RBF part in vertex space), the bias's own RBF coefficients get no
    gradient meanwhile, and baking folds it into the bias: same outputs everywhere, a plain
    HyperSiren."""
    g = torch.Generator().manual_seed(4)
    c = torch.randn(32, 3, generator=g) * 0.1
    net = HyperSiren(5, 3, SMALL, centres=c)
    with torch.no_grad():
        for p in net.parameters():
            p += 0.01 * torch.randn(p.shape, generator=g)
    dt = fine_tune_copy(net, "output_head")
    delta = add_vertex_bias(dt)
    with torch.no_grad():
        delta += 0.02 * torch.randn(delta.shape, generator=g)
    zs, ze = torch.randn(3, 5, generator=g), torch.randn(3, 3, generator=g)
    out = dt(c, zs, ze)
    assert torch.allclose(out - net(c, zs, ze), delta.expand(3, -1, -1), atol=1e-4)
    out.square().sum().backward()
    head = dt.heads[len(dt.shapes) - 1]
    width = dt.shapes[-1][1] - 32
    coeffs = head.bias.grad[: 3 * (width + 32)].view(3, width + 32)
    assert coeffs[:, width:].abs().max() == 0 and coeffs[:, :width].abs().max() > 0
    assert delta.grad.abs().max() > 0
    x = torch.randn(50, 3, generator=g) * 0.1
    with torch.no_grad():
        before = dt(x, zs, ze)
        at_centres = dt(c, zs, ze)  # delta added directly, no R R^-1 product
        bake_vertex_bias(dt)
        assert dt.vertex_bias is None
        assert torch.allclose(dt(x, zs, ze), before, atol=1e-5)
        # the baked bias reproduces at the centres what training saw there
        assert torch.allclose(dt(c, zs, ze), at_centres, atol=1e-5)
        fresh = HyperSiren(5, 3, SMALL, centres=c)
        fresh.load_state_dict(dt.state_dict())
        assert torch.allclose(fresh(x, zs, ze), before, atol=1e-5)


def _written_out_layers(net, x, zs, ze):
    """The displacement with every layer written out, the output layer as W_L(z) [h; rbf(x)]
    + b_L(z) on the concatenated input (dense): (B, P, 3) for x (P, 3), codes (B, K)."""
    layers = net.siren_weights(zs, ze)
    h = x.expand(zs.shape[0], -1, -1)
    for w, b in layers[:-1]:
        h = torch.sin(net.cfg.omega0 * (h @ w.transpose(1, 2) + b[:, None]))
    w, b = layers[-1]
    r = net.rbf(x).expand(zs.shape[0], -1, -1)
    return torch.cat([h, r], -1) @ w.transpose(1, 2) + b[:, None]


def test_shared_template_and_per_code_points_give_the_same_displacement():
    """The output layer's RBF part is computed as one (P, K) x (K, 3B) product when every code
    shares the template and per code otherwise; both equal the layer applied to [h; rbf(x)]."""
    g = torch.Generator().manual_seed(7)
    net = HyperSiren(5, 3, SMALL, centres=torch.randn(32, 3, generator=g) * 0.1)
    with torch.no_grad():
        for p in net.parameters():
            p += 0.05 * torch.randn(p.shape, generator=g)
    x = torch.randn(50, 3, generator=g) * 0.1
    zs, ze = torch.randn(3, 5, generator=g), torch.randn(3, 3, generator=g)
    with torch.no_grad():
        shared = net.displacement(x, zs, ze)
        per_code = net.displacement(x.expand(3, -1, -1).clone(), zs, ze)
        full = _written_out_layers(net, x, zs, ze)
    assert shared.abs().max() > 1e-3
    assert torch.allclose(shared, full, atol=1e-6) and torch.allclose(per_code, full, atol=1e-6)


def test_sparse_template_rbf_product_matches_the_dense_layer_and_its_gradient():
    """With every vertex an RBF centre, the template's (P, K) encoding is applied as a sparse
    CSR product (entries > RBF_SPARSE_EPS): outputs and the gradient of the output head equal
    the written-out dense layer's, and the kept entries are a few percent of P x K."""
    from drlab.runs.lego.deformation import RBF_SPARSE_EPS

    fm = builtin_face()
    cfg = DeformConfig(width=16, rank=4, shape_code=8, expr_code=8, hyper_hidden=16, rbf_centres=-1)
    net = fine_tune_copy(make_network(fm, cfg), "output_head")
    g = torch.Generator().manual_seed(11)
    head = net.heads[len(net.shapes) - 1]
    with torch.no_grad():
        head.bias += 0.05 * torch.randn(head.bias.shape, generator=g)
        head.weight += 0.05 * torch.randn(head.weight.shape, generator=g)
    zs, ze = torch.randn(3, fm.n_shape, generator=g), torch.randn(3, fm.n_expr, generator=g)
    x = fm.template
    w_out = torch.randn(3, fm.n_vertices, 3, generator=g)
    sparse = net.displacement(x, zs, ze)
    assert net._rbf_sparse_memo[0] is net.rbf(x)  # the sparse path ran
    (gs,) = torch.autograd.grad((sparse * w_out).sum(), head.weight)
    dense = _written_out_layers(net, x, zs, ze)
    (gd,) = torch.autograd.grad((dense * w_out).sum(), head.weight)
    assert sparse.abs().max() > 1e-2
    assert torch.allclose(sparse, dense, atol=1e-5)
    assert torch.allclose(gs, gd, rtol=1e-4, atol=1e-4 * float(gd.abs().max()))
    kept = float((net.rbf(x) > RBF_SPARSE_EPS).float().mean())
    assert kept < 0.05, kept


def test_support_mask_confines_every_change_of_dt_to_where_the_exemplar_moved():
    """support_mask: the per-vertex weight is min(1, |M_T - M_I| / (frac max)); Adam steps
    through the masks leave D_T = D_S wherever no RBF centre within reach is in the support
    (and move it inside), for the exemplar's code and any other alike."""
    from drlab.runs.lego.train import masked_step, support_step_masks, support_weights

    MI = torch.zeros(4, 3)
    MT = MI.clone()
    MT[1, 0], MT[2, 1] = 1.0, 0.05
    w = support_weights(MT, MI, 0.1)
    assert torch.allclose(w, torch.tensor([0.0, 1.0, 0.5, 0.0]))

    g = torch.Generator().manual_seed(5)
    c = torch.cat(
        [torch.randn(16, 3, generator=g) * 0.01, torch.randn(16, 3, generator=g) * 0.01 + 1.0]
    )
    cfg = DeformConfig(
        width=32, rank=4, shape_code=8, expr_code=8, hyper_hidden=16, rbf_centres=32, rbf_sigma=0.02
    )
    net = HyperSiren(5, 3, cfg, centres=c)
    dt = fine_tune_copy(net, "output_head")
    support = torch.cat(
        [torch.ones(16), torch.zeros(16)]
    )  # the cluster at 0 moved, not the one at 1
    masks = support_step_masks(dt, support)
    opt = torch.optim.Adam([p for p in dt.parameters() if p.requires_grad], lr=1e-2)
    zs, ze = torch.randn(3, 5, generator=g), torch.randn(3, 3, generator=g)
    for _ in range(5):
        opt.zero_grad()
        (dt(c, zs, ze) - torch.randn(3, 32, 3, generator=g)).square().sum().backward()
        masked_step(opt, masks)
    with torch.no_grad():
        moved = (dt(c, zs, ze) - net(c, zs, ze)).norm(dim=-1)  # (3, 32)
    assert moved[:, :16].min() > 1e-3  # inside the support D_T learned
    assert moved[:, 16:].max() < 1e-6  # outside it nothing moved, for every code


def test_shared_hidden_features_give_d_s_its_own_output():
    """D_S evaluated on hidden features D_T computed for a larger batch of codes equals D_S on
    its own (the LeGO step reuses them) to float32 rounding: bit for bit on one machine, ~2e-7
    apart on another, where MKL blocks the hypernetwork's matmul by batch size; features of the
    wrong code rows are ~7e-2 off. `same_hidden_layers` holds exactly
    when D_T's hidden layers are frozen copies of D_S's (output_head, not hyper, not after a
    hidden parameter changed)."""
    g = torch.Generator().manual_seed(6)
    c = torch.randn(32, 3, generator=g) * 0.1
    ds = HyperSiren(5, 3, SMALL, centres=c)
    with torch.no_grad():
        for p in ds.parameters():
            p += 0.05 * torch.randn(p.shape, generator=g)
    dt = fine_tune_copy(ds, "output_head")
    assert same_hidden_layers(dt, ds)
    assert not same_hidden_layers(fine_tune_copy(ds, "hyper"), ds)
    zs, ze = torch.randn(4, 5, generator=g), torch.randn(4, 3, generator=g)
    with torch.no_grad():
        h = dt.hidden_features(c, zs, ze)
        assert torch.equal(dt(c, zs, ze, hidden=h), dt(c, zs, ze))
        torch.testing.assert_close(
            ds(c, zs[1:], ze[1:], hidden=h[1:]), ds(c, zs[1:], ze[1:]), rtol=1e-6, atol=1e-6
        )
        other = fine_tune_copy(ds, "output_head")
        other.base_w[0] += 1e-3  # a hidden layer changed: no longer the same features
    assert not same_hidden_layers(other, ds)


def _perturbed_small_network(seed: int):
    """(face model, a small HyperSiren with every parameter perturbed so that each code's
    hidden layers differ, the generator that perturbed it) for the hidden-feature tests."""
    fm = builtin_face(10)
    g = torch.Generator().manual_seed(seed)
    net = make_network(fm, DeformConfig(width=64, rank=8, rbf_centres=128))
    with torch.no_grad():
        for p in net.parameters():
            p += 0.05 * torch.randn(p.shape, generator=g)
    return fm, net, g


def test_no_grad_hidden_features_by_convolution_equal_the_batched_matmul():
    """Without a gradient the SIREN's hidden layers run as oneDNN 1x1 convolutions
    (`_hidden_by_convolution`); they compute the matmul path's features up to float rounding,
    and the same bits every call. A layer applied with another code's weights is ~1e-1 off."""
    fm, net, g = _perturbed_small_network(8)
    zs, ze = torch.randn(3, fm.n_shape, generator=g), torch.randn(3, fm.n_expr, generator=g)
    x = fm.template
    ref = net.hidden_features(x, zs, ze)  # grad enabled: the batched matmul
    assert ref.requires_grad
    with torch.no_grad():
        conv = net.hidden_features(x, zs, ze)
        assert torch.equal(conv, net.hidden_features(x, zs, ze))
        torch.testing.assert_close(conv, ref.detach(), rtol=0, atol=2e-5)
        # and so do the network's outputs (D_S's no-grad forward passes)
        out = net(x, zs, ze)
    torch.testing.assert_close(out, net(x, zs, ze).detach(), rtol=0, atol=2e-5)
    # each code's points through that code's own weights (random, strongly code-dependent)
    h = torch.rand(3, 500, 3, generator=g) - 0.5
    layers = [(torch.randn(3, 16, 3, generator=g), torch.randn(3, 16, generator=g))]
    layers.append((torch.randn(3, 8, 16, generator=g) / 4, torch.randn(3, 8, generator=g)))
    want = h
    for w, b in layers:
        want = torch.sin(2.0 * (want @ w.transpose(1, 2) + b[:, None]))
    got = _hidden_by_convolution(h, layers, 2.0)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    other = _hidden_by_convolution(h, [(w.flip(0), b.flip(0)) for w, b in layers], 2.0)
    assert float((other - want).abs().max()) > 0.1


def test_reused_exemplar_row_gives_the_fresh_features_bit_for_bit():
    """hidden_features(..., reuse_first=True) (a LeGO step: row 0 the exemplar's code at every
    step) keeps row 0's features on the network: every call returns what a fresh computation
    returns, bit for bit, while the other rows change; a new first code or a changed hidden
    layer is recomputed, not served from the memo."""
    fm, net, g = _perturbed_small_network(9)
    x = fm.template
    z_ex = (torch.randn(1, fm.n_shape, generator=g), torch.randn(1, fm.n_expr, generator=g))

    def codes(first_s, first_e):
        zs = torch.cat([first_s, torch.randn(3, fm.n_shape, generator=g)])
        return zs, torch.cat([first_e, torch.randn(3, fm.n_expr, generator=g)])

    with torch.no_grad():
        changed = [(z_ex[0] + 0.1, z_ex[1]), z_ex, (z_ex[0], z_ex[1] + 0.1)]  # shape, expression
        for first in (z_ex, z_ex, z_ex, *changed, z_ex):
            zs, ze = codes(*first)
            got = net.hidden_features(x, zs, ze, reuse_first=True)
            assert torch.equal(got, net.hidden_features(x, zs, ze))
        assert torch.equal(net._hidden_memo[1], z_ex[0][0])
        zs, ze = codes(*z_ex)
        net.base_w[1] += 1e-2  # a hidden layer changed in place: the memo is stale
        got = net.hidden_features(x, zs, ze, reuse_first=True)
        assert torch.equal(got, net.hidden_features(x, zs, ze))
    # with a gradient the memo is not used (the features must carry the graph)
    got = net.hidden_features(x, zs, ze, reuse_first=True)
    assert got.requires_grad


def test_exemplar_projection_meets_the_exemplar_and_shifts_every_code_alike():
    """exemplar_projection: after training, adding M_T - D_T(z_ex) to the vertex-space shared
    displacement makes D_T(z_ex) = M_T at the centres, moves D_T at every other code by the same
    residual (the code-dependent weights are left as trained), reports the residual's mean
    length, and survives baking into a plain HyperSiren."""
    from drlab.runs.lego.train import project_exemplar

    g = torch.Generator().manual_seed(8)
    c = torch.randn(32, 3, generator=g) * 0.1
    net = HyperSiren(5, 3, SMALL, centres=c)
    dt = fine_tune_copy(net, "output_head")
    delta = add_vertex_bias(dt)
    with torch.no_grad():
        for p in dt.parameters():  # a "trained" D_T: code-dependent weights moved too
            if p.requires_grad:
                p += 0.01 * torch.randn(p.shape, generator=g)
    z_ex = (torch.randn(1, 5, generator=g), torch.randn(1, 3, generator=g))
    MT = c + 0.03 * torch.randn(c.shape, generator=g)
    zs, ze = torch.randn(3, 5, generator=g), torch.randn(3, 3, generator=g)
    with torch.no_grad():
        res = MT - dt(c, *z_ex)[0]
        before = dt(c, zs, ze)
    removed = project_exemplar(dt, delta, c, z_ex, MT)
    assert abs(removed - float(res.norm(dim=-1).mean())) < 1e-7 and removed > 1e-3
    with torch.no_grad():
        assert torch.allclose(dt(c, *z_ex)[0], MT, atol=1e-6)
        assert torch.allclose(dt(c, zs, ze) - before, res.expand(3, -1, -1), atol=1e-6)
        bake_vertex_bias(dt)
        assert torch.allclose(dt(c, *z_ex)[0], MT, atol=1e-5)


def test_exemplar_projection_with_fewer_centres_is_the_vertex_loss_minimiser():
    """With K < N RBF centres, delta moves the template's vertices through the RBF: the
    projection is then L_vert's least-squares minimiser over delta (its gradient vanishes there,
    and the exemplar's vertex loss falls) while the code-dependent weights stay as they were."""
    from drlab.runs.lego.train import project_exemplar

    g = torch.Generator().manual_seed(9)
    template = torch.randn(60, 3, generator=g) * 0.1
    net = HyperSiren(5, 3, SMALL, centres=template[::4].clone())  # 15 centres
    dt = fine_tune_copy(net, "output_head")
    delta = add_vertex_bias(dt)
    z_ex = (torch.randn(1, 5, generator=g), torch.randn(1, 3, generator=g))
    MT = template + 0.03 * torch.randn(template.shape, generator=g)
    frozen = {k: v.clone() for k, v in dt.state_dict().items()}

    def vert_loss():
        return (dt(template, *z_ex)[0] - MT).square().sum()

    before = float(vert_loss().detach())
    project_exemplar(dt, delta, template, z_ex, MT)
    loss = vert_loss()
    (grad,) = torch.autograd.grad(loss, delta)
    assert float(loss.detach()) < 0.9 * before
    assert float(grad.abs().max()) < 1e-4 * before
    assert all(torch.equal(v, dt.state_dict()[k]) for k, v in frozen.items())


def test_frozen_feature_layer_gradients_are_autograds():
    """The output layer over frozen features (`_FrozenFeatureLayer`, a LeGO D_T step's) gives
    torch's own product and the weight and bias gradients autograd gives for it (the weight's
    from the other operand order: equal to float rounding), and no gradient for the features."""
    from drlab.runs.lego.deformation import _FrozenFeatureLayer

    g = torch.Generator().manual_seed(11)
    h = torch.randn(3, 50, 16, generator=g)
    w0, b0 = torch.randn(3, 3, 16, generator=g), torch.randn(3, 3, generator=g)
    up = torch.randn(3, 50, 3, generator=g)
    grads = []
    for fn in (_FrozenFeatureLayer.apply, lambda h, w, b: torch.baddbmm(b[:, None], h, w.mT)):
        w, b = w0.clone().requires_grad_(True), b0.clone().requires_grad_(True)
        out = fn(h, w, b)
        (out * up).sum().backward()
        grads.append((out.detach(), w.grad, b.grad))
    (o1, w1, b1), (o2, w2, b2) = grads
    assert torch.equal(o1, o2)
    assert torch.allclose(w1, w2, rtol=1e-5, atol=1e-5) and torch.allclose(b1, b2, rtol=1e-6)
    assert float(w1.abs().max()) > 1.0


def test_least_squares_init_qr_matches_svd_and_repeats_its_bits():
    """driver="qr" (the bench's) reaches gelsd's residual and its answer to float rounding,
    and a second run gives the same bits (LAPACK's gelsy, torch's CPU default, did not across
    runs: probe 62); an unknown driver is refused."""
    fm = builtin_face(10)

    def init(driver):
        torch.manual_seed(0)
        net = make_network(fm, DeformConfig(width=64, rank=8, rbf_centres=128))
        res = least_squares_init(net, fm, n_samples=500, driver=driver)
        return res, torch.cat([p.detach().reshape(-1) for p in net.parameters()])

    r_svd, p_svd = init("gelsd")
    r_qr, p_qr = init("qr")
    assert r_qr == pytest.approx(r_svd, rel=1e-9)
    assert torch.allclose(p_qr, p_svd, atol=1e-5, rtol=0)
    assert torch.equal(init("qr")[1], p_qr)
    with pytest.raises(ValueError, match="driver must be gelsd or qr, got 'gelsy'"):
        least_squares_init(make_network(fm), fm, n_samples=10, driver="gelsy")
