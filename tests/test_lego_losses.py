"""LeGO losses and metrics: known values, invariances, the directional terms, finite differences,
the penetration count (no rendering)."""

import math

import torch

from drlab.runs.lego import losses as L


def _tri_mesh():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]])
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    return v, f


def test_vertex_loss_known_value():
    a = torch.zeros(5, 3)
    b = torch.zeros(5, 3)
    b[:, 0] = 2.0
    assert math.isclose(float(L.vertex_loss(a, b)), 4.0)


def test_style_loss_sees_orientation():
    """Same normals -> 0; every face inside out -> 2. A loss blind to orientation (|cos| or
    cos^2) gives 0 for the mirrored mesh and fails here."""
    v, f = _tri_mesh()
    assert float(L.style_loss(v, v, f)) < 1e-7
    assert float(L.style_loss(2 * v + 1, v, f)) < 1e-6  # translation and scale keep normals
    flat = v.clone()
    flat[:, 2] = 0.0
    # swapping x and y mirrors the flat mesh: every face normal reverses
    assert math.isclose(float(L.style_loss(flat[:, [1, 0, 2]], flat, f)), 2.0, rel_tol=1e-6)
    # a half-turn about the x axis keeps the line of each normal but flips its direction
    rot = flat * torch.tensor([1.0, -1.0, -1.0])
    assert math.isclose(float(L.style_loss(rot, flat, f)), 2.0, rel_tol=1e-6)


def test_style_loss_gradient_slope_matches_finite_differences():
    v, f = _tri_mesh()
    t = v.clone()
    t[3, 2] = -0.3
    x = v.clone().double().requires_grad_(True)
    L.style_loss(x, t.double(), f).backward()
    eps = 1e-6
    ad, fd = [], []
    for i in range(4):
        for j in range(3):
            p, m = v.clone().double(), v.clone().double()
            p[i, j] += eps
            m[i, j] -= eps
            fd.append(float(L.style_loss(p, t.double(), f) - L.style_loss(m, t.double(), f)) / 2e-6)
            ad.append(float(x.grad[i, j]))
    ad, fd = torch.tensor(ad), torch.tensor(fd)
    slope = float((ad * fd).sum() / (fd * fd).sum())
    assert abs(slope - 1) < 0.1 and float((ad - fd).abs().max()) < 1e-5


def _renders(seed, n=3, h=16):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        nrm = torch.randn(h, h, 3, generator=g)
        out.append(
            {
                "normals": nrm / nrm.norm(dim=-1, keepdim=True),
                "mask": torch.rand(h, h, 1, generator=g),
            }
        )
    return out


def test_embedding_blocks_are_unit_deterministic_and_nonlinear():
    E = L.GeometricEmbedding(levels=3, channels=4, seed=0)
    r1, r2 = _renders(0), _renders(1)
    e1 = E(r1)
    assert len(e1) == 3 * 3  # views x levels
    assert all(abs(float(b.norm()) - 1) < 1e-5 for b in e1)
    assert all(torch.equal(a, b) for a, b in zip(e1, L.GeometricEmbedding(3, 4, seed=0)(r1)))
    # not a linear map: the direction of E(a + t d) - E(a) turns with t (constant if linear)
    d = r2
    small = E([{k: a[k] + 0.1 * b[k] for k in a} for a, b in zip(r1, d)])
    big = E([{k: a[k] + 3.0 * b[k] for k in a} for a, b in zip(r1, d)])
    turn = [float(1 - L.safe_cos(b - a, s - a)) for a, s, b in zip(e1, small, big)]
    assert sum(turn) / len(turn) > 0.05, turn
    # a brighter copy of the same image has the same (normalised) block
    scaled = [{k: 2.0 * v[k] for k in v} for v in r1]
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(e1, E(scaled)))


def _written_out_embedding(E, renders):
    """E's definition written out with kornia's own pyramid: per view and level, the 3x3
    filter bank, [relu(y); relu(-y)] flattened channel-major, divided by its norm."""
    import kornia

    x = torch.stack([torch.cat([r[p] for p in E.passes], -1) for r in renders])
    x = x.permute(0, 3, 1, 2).contiguous()
    blocks = []
    for lev in kornia.geometry.transform.build_pyramid(x, E.levels):
        y = torch.nn.functional.conv2d(lev, E.filters(x.shape[1]), padding=1)
        f = torch.cat([torch.relu(y), torch.relu(-y)], 1).flatten(1)
        blocks += list(f / f.norm(dim=1, keepdim=True))
    return blocks


def test_embedding_is_its_written_out_definition_up_to_the_order_inside_a_block():
    """The batched, fused embedding (stride-2 pyramid, one-function concatenated ReLU,
    pixel-major blocks) equals the definition written with kornia: each block holds the same
    entries (sorted), every dot product between two meshes' blocks (all a loss reads) is the
    same, and so are the gradients of a loss of them w.r.t. the images."""
    E = L.GeometricEmbedding(levels=3, channels=4, seed=2)
    meshes = [_renders(s, n=3, h=32) for s in (5, 6)]
    for m in meshes:
        for r in m:
            r["mask"][:6] = 0.0  # background: zero entries, where the ReLUs' kinks sit
            r["normals"][:6] = 0.0
            for t in r.values():
                t.requires_grad_(True)
    got = E.many(meshes)
    ref = [_written_out_embedding(E, m) for m in meshes]
    for e, r in zip(got, ref):
        assert len(e) == len(r) == 3 * 3
        for a, b in zip(e, r):
            assert torch.allclose(a.sort().values, b.sort().values, atol=1e-6)
    for a0, a1, b0, b1 in zip(got[0], got[1], ref[0], ref[1]):
        assert abs(float((a0 * a1).sum().detach() - (b0 * b1).sum().detach())) < 1e-5
    loss_got = L.embedding_loss(got[0], got[1]) + L.in_loss(got[0], got[1], got[1], got[0])
    loss_ref = L.embedding_loss(ref[0], ref[1]) + L.in_loss(ref[0], ref[1], ref[1], ref[0])
    imgs = [t for m in meshes for r in m for t in r.values()]
    g_got = torch.autograd.grad(loss_got, imgs)
    g_ref = torch.autograd.grad(loss_ref, imgs)
    num = sum(float((a - b).square().sum()) for a, b in zip(g_got, g_ref)) ** 0.5
    den = sum(float(b.square().sum()) for b in g_ref) ** 0.5
    assert den > 0 and num / den < 1e-4, num / den


def test_embedding_of_a_renderers_view_images_reads_them_in_place_with_the_same_gradients():
    """Images that are consecutive views of one flat tensor per pass (how the renderer hands
    out its views: `BatchedRayCast.split`) go into the embedding as one view of that tensor
    (`losses._consecutive_views`); the embedding's responses and the gradients reaching the flat
    tensors equal, bit for bit, those of the same images as separate tensors (stacked one by
    one). Views in another order, or not covering their tensor end to end, take the stacking
    path."""
    E = L.GeometricEmbedding(levels=2, channels=4, seed=3)
    g = torch.Generator().manual_seed(4)
    V, h = 3, 16

    def flat_renders():
        nrm = torch.randn(4 * V * h * h, generator=g).requires_grad_(True)  # normals + depth
        cov = torch.rand(V * h * h, 1, generator=g).requires_grad_(True)
        n_views = torch.split(nrm[: 3 * V * h * h].reshape(-1, 3), [h * h] * V)
        m_views = torch.split(cov, [h * h] * V)
        views = [
            {"normals": a.reshape(h, h, 3), "mask": b.reshape(h, h, 1)}
            for a, b in zip(n_views, m_views)
        ]
        return views, (nrm, cov)

    meshes, leaves = zip(*[flat_renders() for _ in range(2)])
    blocks = [L._consecutive_views([v["normals"] for v in m]) for m in meshes]
    assert all(b is not None and b._base is m[0]["normals"]._base for b, m in zip(blocks, meshes))
    assert L._consecutive_views([v["normals"] for v in meshes[0][::-1]]) is None
    assert L._consecutive_views([v["mask"] for v in meshes[0][:2]]) is not None
    copies = [
        [{p: t.detach().clone().requires_grad_(True) for p, t in v.items()} for v in m]
        for m in meshes
    ]
    assert all(L._consecutive_views([v["normals"] for v in m]) is None for m in copies)
    got, ref = E.many(list(meshes)), E.many(copies)
    shared_got, shared_ref = got[0].responses[0], ref[0].responses[0]
    assert all(torch.equal(a, b) for a, b in zip(shared_got.ys, shared_ref.ys))
    w = [torch.randn(y.shape, generator=g) for y in shared_ref.ys]
    ga = torch.autograd.grad(
        sum((y * c).sum() for y, c in zip(shared_got.ys, w)), [t for lv in leaves for t in lv]
    )
    gb = torch.autograd.grad(
        sum((y * c).sum() for y, c in zip(shared_ref.ys, w)),
        [t for m in copies for v in m for t in v.values()],
    )
    # the copies' per-image gradients, laid out as the flat tensors
    for k, m in enumerate(copies):
        n_want = torch.cat([v["normals"].reshape(-1) for v in m])
        m_want = torch.cat([v["mask"].reshape(-1) for v in m])
        gn = torch.cat([gb[2 * (k * V + j)].reshape(-1) for j in range(V)])
        gm = torch.cat([gb[2 * (k * V + j) + 1].reshape(-1) for j in range(V)])
        assert torch.equal(ga[2 * k][: n_want.numel()], gn)
        assert float(ga[2 * k][n_want.numel() :].abs().sum()) == 0.0  # the depth part
        assert torch.equal(ga[2 * k + 1].reshape(-1), gm) and m_want.numel() == gm.numel()
        assert float(gn.abs().sum()) > 0


def test_pyramid_level_is_kornias_pyrdown():
    """One stride-2 6x6 correlation = kornia's blur + bilinear half-size resize (even sizes);
    odd sizes are kornia's own."""
    import kornia

    g = torch.Generator().manual_seed(3)
    for shape in ((2, 4, 16, 16), (1, 3, 8, 12), (2, 4, 15, 14), (1, 1, 2, 2)):
        x = torch.randn(shape, generator=g)
        ref = kornia.geometry.transform.pyrdown(x)
        assert torch.allclose(L.pyramid_down(x), ref, atol=1e-6), shape


def test_reflect_pad_is_torchs_with_its_gradient():
    """`_ReflectPad2` = torch's reflection padding of 2, values equal bit for bit and the
    gradient torch's (float64, both layouts, the smallest size the pyramid pads: 4)."""
    g = torch.Generator().manual_seed(7)
    for shape, last in (((2, 4, 16, 12), True), ((1, 3, 4, 6), False), ((2, 1, 4, 4), True)):
        x = torch.randn(shape, generator=g, dtype=torch.float64)
        if last:
            x = x.contiguous(memory_format=torch.channels_last)
        x.requires_grad_(True)
        got = L._ReflectPad2.apply(x)
        ref = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="reflect")
        assert torch.equal(got, ref), shape
        w = torch.randn(ref.shape, generator=g, dtype=torch.float64)
        (ga,) = torch.autograd.grad((got * w).sum(), x)
        (gb,) = torch.autograd.grad((ref * w).sum(), x)
        assert torch.allclose(ga, gb, rtol=1e-12, atol=1e-12), shape


def test_unit_crelu_gradient_is_the_written_out_ones():
    """`_UnitCRelu` = [relu(y); relu(-y)] / |y| per sample, with the same gradient (float64
    gradcheck, and against autograd of the written-out form including exact zeros)."""
    g = torch.Generator().manual_seed(4)
    y = torch.randn(3, 4, 5, 2, dtype=torch.float64, generator=g)
    y[:, 0] = 0.0
    y.requires_grad_(True)

    def written(v):
        f = torch.stack([torch.relu(v), torch.relu(-v)], -2)
        return f / v.flatten(1).norm(dim=1).reshape(-1, 1, 1, 1, 1)

    assert torch.allclose(L._UnitCRelu.apply(y), written(y))
    w = torch.randn(3, 4, 5, 2, 2, dtype=torch.float64, generator=g)
    (a,) = torch.autograd.grad((L._UnitCRelu.apply(y) * w).sum(), y)
    (b,) = torch.autograd.grad((written(y) * w).sum(), y)
    assert torch.allclose(a, b, atol=1e-12)
    y2 = torch.randn(2, 3, 4, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(L._UnitCRelu.apply, (y2,))


def _unit_blocks(seed, n=6, d=20):
    g = torch.Generator().manual_seed(seed)
    return [b / b.norm() for b in torch.randn(n, d, generator=g)]


def test_in_and_across_are_different_functions_with_their_own_optima():
    eT, eI, eS, x = (_unit_blocks(s) for s in range(4))
    a, i = L.across_loss(eT, eI, x, eS), L.in_loss(eT, eI, x, eS)
    assert abs(float(a) - float(i)) > 1e-2, (float(a), float(i))
    # across is 0 when D_T(z_s) - D_S(z_s) points like M_T - M_I (any positive length)...
    t_across = [s + 0.37 * (st - ii) for st, ii, s in zip(eT, eI, eS)]
    assert float(L.across_loss(eT, eI, t_across, eS)) < 1e-4
    # ... which leaves L_in > 0; in is 0 when D_T(z_s) - M_T points like D_S(z_s) - M_I
    assert float(L.in_loss(eT, eI, t_across, eS)) > 1e-2
    t_in = [st + 2.0 * (s - ii) for st, ii, s in zip(eT, eI, eS)]
    assert float(L.in_loss(eT, eI, t_in, eS)) < 1e-4
    assert float(L.across_loss(eT, eI, t_in, eS)) > 1e-2
    # directions, not lengths: opposite direction -> 2
    t_opp = [s - (st - ii) for st, ii, s in zip(eT, eI, eS)]
    assert abs(float(L.across_loss(eT, eI, t_opp, eS)) - 2.0) < 1e-4


def test_across_weighs_each_block_by_the_length_of_its_style_difference():
    """Two blocks whose exemplar differences E(M_T) - E(M_I) are 3 and 1 long: the sampled
    difference aligned in the first (loss 0) and opposite in the second (loss 2) gives
    L_across = 2 * 1 / (3 + 1) = 0.5 (weights |d|, normalised): not 1 (unweighted), 0.2 (|d|^2)
    or 1.5 (the weights swapped). The fused path (`across_from_dots`) is held equal to this one
    by `test_registered_render_terms_equal_the_written_out_losses`."""
    e = lambda *xs: [torch.tensor(x, dtype=torch.float64) for x in xs]  # noqa: E731
    eI = e([0.0, 0.0], [0.0, 0.0])
    eT = e([3.0, 0.0], [0.0, 1.0])
    eS = e([0.0, 0.0], [0.0, 0.0])
    x = e([0.5, 0.0], [0.0, -2.0])  # aligned with block 0's difference, opposite to block 1's
    got = float(L.across_loss(eT, eI, x, eS, delta=0.0))
    assert abs(got - 0.5) < 1e-12, got


def test_directional_losses_bounded_at_zero_difference():
    """D_T = D_S at initialisation: the across difference is exactly 0, the loss 1, and the
    gradient finite."""
    eT, eI, eS = (_unit_blocks(s) for s in range(3))
    x = [b.clone().requires_grad_(True) for b in eS]
    loss = L.across_loss(eT, eI, x, eS)
    loss.backward()
    assert abs(float(loss.detach()) - 1.0) < 1e-6
    assert all(torch.isfinite(b.grad).all() for b in x)


def test_embedding_loss_known_value():
    a, b = _unit_blocks(0), _unit_blocks(1)
    want = sum(float(((x - y) ** 2).sum()) for x, y in zip(a, b)) / len(a)
    assert math.isclose(float(L.embedding_loss(a, b)), want, rel_tol=1e-6)
    assert float(L.embedding_loss(a, a)) == 0.0


def test_registered_terms_resolve_and_render_terms_vanish_without_renders():
    from drlab.framework.lab.registry import resolve_losses

    terms = resolve_losses({n: 1.0 for n in ("lego_vert", "lego_geo", "lego_in", "lego_across")})
    v, f = _tri_mesh()
    t = L.LegoTerms(out_ex=v, target=v + 1, out_style=v[None], faces=f)
    vals = {k: float(fn(t)) for k, (fn, _) in terms.items()}
    assert vals == {"lego_vert": 3.0, "lego_geo": 0.0, "lego_in": 0.0, "lego_across": 0.0}


def test_metrics():
    v, f = _tri_mesh()
    assert float(L.flipped_fraction(v, v, f)) == 0.0
    w = v.clone()
    w[3, 2] = -5.0  # folds the second triangle over
    w[3, 0], w[3, 1] = 0.0, 0.0
    assert float(L.flipped_fraction(w, v, f)) == 0.5
    assert math.isclose(
        float(L.mean_vertex_distance(v + torch.tensor([3.0, 4, 0]), v)), 5.0, rel_tol=1e-6
    )


def test_penetration_count_on_the_face_model():
    """Eye and mouth vertices inside the head: none on plausible faces (open jaw, closed eyes),
    many when the lower lip is pushed up through the upper one (jaw_open < 0); and the winding
    number is 1 inside, 0 outside."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.losses.mesh import penetration_count, winding_numbers
    from drlab.runs.lego.evaluate import eye_mouth_vertices

    fm = builtin_face(16)
    q = eye_mouth_vertices(fm)
    wn = winding_numbers(torch.tensor([[0.0, 0, 0], [3.0, 0, 0]]), fm.template.double(), fm.faces)
    assert abs(float(wn[0]) - 1) < 1e-6 and abs(float(wn[1])) < 1e-6
    beta = torch.randn(fm.n_shape, generator=torch.Generator().manual_seed(0))
    for kw in ({}, {"jaw_open": 1.0}, {"eye_close": 1.0}, {"smile": 1.0}):
        assert penetration_count(fm.vertices(beta, fm.expression(**kw)), fm.faces, q) == 0, kw
    bad = fm.vertices(beta, fm.expression(jaw_open=-1.0))
    assert penetration_count(bad, fm.faces, q) >= 3
    # a smooth dent over the eye is not a penetration: its bottom is reachable from outside
    V = fm.vertices(beta)
    c = V[q[0]]
    dent = V - torch.tensor([0.0, 0.0, 0.06]) * torch.exp(-((V - c) ** 2).sum(-1) / 0.005)[:, None]
    assert penetration_count(dent, fm.faces, q) == 0


def test_penetration_count_is_exact_on_a_ball_pushed_into_a_head():
    """A small ball (42 vertices) pushed part-way into a big one (the head): exactly its
    vertices inside the big ball's surface penetrate (counted here by their distance from the
    big ball's centre, none within 0.035 of that surface), at the default probe offset and at
    any smaller one that keeps the probe point on the same side of that surface."""
    import numpy as np
    import trimesh

    from drlab.losses.mesh import penetration_count

    head = trimesh.creation.icosphere(4, radius=1.0)
    ball = trimesh.creation.icosphere(1, radius=0.3)
    bv = np.asarray(ball.vertices) + [1.005, 0.0, 0.05]
    V = torch.tensor(np.vstack([head.vertices, bv]))
    F = torch.tensor(np.vstack([head.faces, np.asarray(ball.faces) + len(head.vertices)]))
    query = torch.arange(len(head.vertices), len(V))
    r = np.linalg.norm(bv, axis=1)
    gap = np.abs(r - 1.0).min()  # the head's flat faces sit within 0.001 of radius 1
    h = ball.edges_unique_length.max()  # the probe moves by offset * (mean edge length) <= this
    expected = int((r < 1.0).sum())
    assert gap > 0.03 and 10 < expected < len(bv) - 10, (gap, expected)
    for offset in (0.05, 0.1, 0.15):
        assert offset * h < gap
        assert penetration_count(V, F, query, offset) == expected, offset
    assert penetration_count(V, F, query) == expected  # the default offset, 0.25


def test_style_weights_mark_only_where_the_exemplar_pair_differs():
    v, f = _tri_mesh()
    w = L.style_weights(v, v, f, tau=0.05)
    assert torch.equal(w, torch.zeros(2))
    moved = v.clone()
    moved[3, 2] += 0.5  # only the second face changes its normal
    w = L.style_weights(moved, v, f, tau=0.05)
    assert float(w[0]) == 0.0 and float(w[1]) == 1.0
    assert torch.equal(L.style_weights(moved, v, f, tau=0.0), torch.ones(2))


def test_masked_style_loss_keeps_the_sampled_identity_outside_the_style():
    """Zero when the prediction has M_T's normals where the pair differs and the source's
    elsewhere; the unmasked seed form is not (it pulls the second face to M_T's normal)."""
    v, f = _tri_mesh()
    target = v.clone()
    target[3, 2] += 0.5  # the style turns face 1
    source = v.clone()
    source[0, 2] += 0.3  # the sampled identity differs from the exemplar at face 0
    pred = source.clone()
    pred[3, 2] += 0.5 + (source[3, 2] - v[3, 2])  # the style applied to the identity
    w = torch.tensor([0.0, 1.0])
    # face 1 of pred: vertices 1, 3, 2 -- same as target's (vertex 0 is not on face 1)
    assert float(L.masked_style_loss(pred, target, source, f, w)) < 1e-7
    assert float(L.style_loss(pred, target, f)) > 1e-3
    # off the style, a prediction that copies M_T's normals is penalised
    assert float(L.masked_style_loss(target, target, source, f, w)) > 1e-3


def test_transfer_prior_anchors_what_normals_cannot_see():
    """A translation and a uniform scale of a sampled face leave L_style unchanged (the drift
    the prior exists for) and cost the prior |delta|^2; the prior is 0 at displacement transfer
    and known in value."""
    v, f = _tri_mesh()
    style = torch.zeros_like(v)
    style[3, 2] = 0.5
    target, identity = v + style, v
    source = v.clone()
    source[0, 2] += 0.3
    pred = (source + style)[None]
    t = L.LegoTerms(
        out_ex=target, target=target, out_style=pred, faces=f, src_style=source[None], identity=v
    )
    t.style_w = torch.ones(2)
    assert float(L.lego_transfer_prior(t)) == 0.0
    shift = torch.tensor([0.1, -0.2, 0.2])
    for moved in (pred + shift, pred * 1.5):
        t2 = L.LegoTerms(
            out_ex=target, target=target, out_style=moved, faces=f, src_style=source[None]
        )
        t2.identity, t2.style_w = identity, t.style_w
        assert abs(float(L.lego_style(t2)) - float(L.lego_style(t))) < 1e-6
        assert float(L.lego_transfer_prior(t2)) > 1e-3
    t3 = L.LegoTerms(
        out_ex=target, target=target, out_style=pred + shift, faces=f, src_style=source[None]
    )
    t3.identity = identity
    assert abs(float(L.lego_transfer_prior(t3)) - float(shift.square().sum())) < 1e-6


def test_batched_embedding_and_block_losses_equal_the_per_block_forms():
    """`many` gives each mesh the embedding a call of its own gives, and the vectorised losses
    equal their per-block definitions written out as loops (blocks of different sizes)."""
    E = L.GeometricEmbedding(levels=2, channels=4, seed=1)
    meshes = [_renders(s, n=3) for s in range(4)]
    meshes = [m + [{k: v[:8, :8] for k, v in m[0].items()}] for m in meshes]  # 2 resolutions
    batched = E.many(meshes)
    for m, e in zip(meshes, batched):
        single = E(m)
        assert len(e) == len(single) == 4 * 2
        assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(e, single))
    eT, eI, eS, x = batched
    ref = [t - i for t, i in zip(eT, eI)]
    w = torch.stack([r.norm() for r in ref])
    w = w / w.sum()
    across = sum(wb * (1 - L.safe_cos(a - s, r)) for wb, a, s, r in zip(w, x, eS, ref))
    inn = sum(1 - L.safe_cos(a - t, s - i) for a, t, s, i in zip(x, eT, eS, eI)) / len(x)
    geo = sum(((a - t) ** 2).sum() for a, t in zip(x, eT)) / len(x)
    assert math.isclose(float(L.across_loss(eT, eI, x, eS)), float(across), rel_tol=1e-5)
    assert math.isclose(float(L.in_loss(eT, eI, x, eS)), float(inn), rel_tol=1e-5)
    assert math.isclose(float(L.embedding_loss(x, eT)), float(geo), rel_tol=1e-5)


def test_descent_check_measures_where_a_gradient_moves_towards_the_truth():
    """`drlab lego prefer`'s descent columns: a gradient pointing from the truth to x (x - GT)
    has cosine 1 and its best step lands on GT; one pointing away gets cosine -1 and no step
    (the error stays x's); an orthogonal one cosine 0; the best step is the least-squares one."""
    from drlab.runs.lego.diagnostics import descent_check

    g = torch.Generator().manual_seed(0)
    x, gt = torch.randn(20, 3, generator=g), torch.randn(20, 3, generator=g)
    err_x = float((x - gt).norm(dim=-1).mean())
    cos, t, e = descent_check(x, 0.5 * (x - gt), gt)
    assert abs(cos - 1) < 1e-9 and abs(t - 2) < 1e-9 and e < 1e-6
    cos, t, e = descent_check(x, gt - x, gt)
    assert abs(cos + 1) < 1e-9 and t == 0 and abs(e - err_x) < 1e-6
    d = (gt - x).flatten()
    o = torch.randn(60, generator=g)
    o = (o - (o @ d) / (d @ d) * d).reshape(20, 3)  # orthogonal to gt - x
    cos, t, e = descent_check(x, o, gt)
    assert abs(cos) < 1e-5 and abs(e - err_x) < 1e-4
    mixed = -(gt - x) - o  # descent direction (gt - x) + o: best step t = |d|^2 / |-g|^2
    cos, t, e = descent_check(x, mixed, gt)
    want = float(d @ d) / float(mixed.flatten() @ mixed.flatten())
    assert abs(t - want) < 1e-6 and 0 < cos < 1
    ts = torch.linspace(0, 2 * want, 201, dtype=torch.float64)
    sq = [float((x.double() - s * mixed.double() - gt.double()).square().sum()) for s in ts]
    assert abs(float(ts[int(torch.tensor(sq).argmin())]) - t) <= float(ts[1] - ts[0])


def test_registered_render_terms_equal_the_written_out_losses():
    """lego_geo, lego_in and lego_across read one shared set of per-block dot products
    (`render_term_dots`); their values and their gradients w.r.t. every image equal those of
    `embedding_loss`, `in_loss` and `across_loss` written out (blocks of two sizes, nearly
    equal meshes as late in a fit), and the dot products' own backward passes a float64
    gradcheck."""
    E = L.GeometricEmbedding(levels=2, channels=4, seed=1)
    base = _renders(7, n=3)
    meshes = []
    for s in range(5):  # T, I, S, X, Z: X 1e-3 away from T, the others far
        noise = _renders(20 + s, n=3)
        k = {0: 0.0, 3: 1e-3}.get(s, 0.5)
        m = [{p: base[i][p] + k * noise[i][p] for p in base[i]} for i in range(3)]
        m += [{p: v[:8, :8] for p, v in m[0].items()}]  # a second resolution
        for r in m:
            for t in r.values():
                t.requires_grad_(True)
        meshes.append(m)
    eT, eI, eS, eX, eZ = E.many(meshes)
    terms = L.LegoTerms(
        out_ex=torch.zeros(1, 3),
        target=torch.zeros(1, 3),
        out_style=torch.zeros(1, 1, 3),
        faces=torch.zeros(0, 3, dtype=torch.long),
        e_T=eT,
        e_I=eI,
        e_S=eS,
        e_ex=eX,
        e_s=eZ,
    )
    got = [L.lego_geo(terms), L.lego_in(terms), L.lego_across(terms)]
    ref = [L.embedding_loss(eX, eT), L.in_loss(eT, eI, eZ, eS), L.across_loss(eT, eI, eZ, eS)]
    imgs = [t for m in meshes for r in m for t in r.values()]
    for a, b in zip(got, ref):
        assert math.isclose(a.item(), b.item(), rel_tol=1e-5), (a.item(), b.item())
        ga = torch.autograd.grad(a, imgs, retain_graph=True, allow_unused=True)
        gb = torch.autograd.grad(b, imgs, retain_graph=True, allow_unused=True)
        z = lambda g, t: torch.zeros_like(t) if g is None else g  # noqa: E731
        num = sum(float((z(x, t) - z(y, t)).square().sum()) for x, y, t in zip(ga, gb, imgs))
        den = sum(float(z(y, t).square().sum()) for y, t in zip(gb, imgs))
        assert den > 0 and (num / den) ** 0.5 < 1e-4, (num / den) ** 0.5
    assert got[0].item() < 1e-3 < got[1].item()  # the near pair is near
    g = torch.Generator().manual_seed(3)
    sizes = [5, 5, 3, 3, 3]
    flats = [
        torch.randn(sum(sizes), dtype=torch.float64, generator=g).requires_grad_(True)
        for _ in range(5)
    ]
    layout = L.BlockEmbedding.from_sizes(flats[0].detach(), sizes)
    assert torch.autograd.gradcheck(lambda *f: L._RenderTermDots.apply(layout, *f), flats)


def test_unit_crelu_rows_is_the_concatenated_unit_crelu():
    """`_UnitCReluRows` writes what `torch.cat([_UnitCRelu(y).reshape(M, -1) ...], 1)`
    computes, bit for bit, and its gradient passes a float64 gradcheck."""
    g = torch.Generator().manual_seed(5)
    M = 3
    ys = [torch.randn(M * 2, 4, 4, 3, generator=g), torch.randn(M * 1, 2, 2, 3, generator=g)]
    ys[0][1, :2] = 0.0  # the ReLUs' kinks
    ref = torch.cat([L._UnitCRelu.apply(y).reshape(M, -1) for y in ys], 1)
    assert torch.equal(L._UnitCReluRows.apply(M, *ys), ref)
    y64 = [y.double().requires_grad_(True) for y in ys]
    y64[0].data[1, :2] += 0.3  # off the kinks, where gradcheck's differences are defined
    assert torch.autograd.gradcheck(lambda *y: L._UnitCReluRows.apply(M, *y), y64)


def test_a_scene_of_another_layout_is_named_before_the_embedding():
    """A registered scene whose renders are not what LeGO's losses read (a mask of (H, W)
    instead of (H, W, 1), a missing pass, views of different sizes across meshes) fails in
    `draw_many` with a ValueError naming the scene and the pass (it failed inside the embedding
    with "Tensors must have same number of dimensions")."""
    import pytest

    from drlab.runs.lego.train import draw_many

    class UserScene:
        def __init__(self, mask_shape=(4, 4, 1), normals=True, grow=False):
            self.mask_shape, self.normals, self.grow = mask_shape, normals, grow

        def render(self, v, seed=0, cameras=None):
            k = 1 + int(self.grow) * int(v.sum() > 0)  # a second mesh twice the size
            view = {
                "mask": torch.zeros(*[k * d for d in self.mask_shape[:2]], *self.mask_shape[2:])
            }
            if self.normals:
                view["normals"] = torch.zeros(4 * k, 4 * k, 3)
            return [view, dict(view)]

    meshes = [(torch.zeros(3, 3), "a"), (torch.ones(3, 3), "b")]
    assert len(draw_many(UserScene(), meshes, 0, None)) == 2
    for scene, why in (
        (
            UserScene(mask_shape=(4, 4)),
            "view 0 of mesh 0: pass 'mask' must be \\(H, W, 1\\), got \\(4, 4\\)",
        ),
        (
            UserScene(normals=False),
            "view 0 of mesh 0: pass 'normals' must be \\(H, W, 3\\), got NoneType",
        ),
        (UserScene(grow=True), "view 0: mesh 1's 'normals' is \\(8, 8\\), mesh 0's \\(4, 4\\)"),
    ):
        with pytest.raises(ValueError, match="scene .*UserScene: " + why):
            draw_many(scene, meshes, 0, None)
