"""LeGO losses: known values, invariances, and finite-difference gradients (no rendering)."""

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


def test_style_loss_zero_for_same_and_two_for_flipped():
    v, f = _tri_mesh()
    assert float(L.style_loss(v, v, f)) < 1e-7
    # translation and uniform scale keep normals
    assert float(L.style_loss(2 * v + 1, v, f)) < 1e-6
    # reversing the orientation of every face gives cos = -1
    flipped = (1 - (L.face_normals(v, f[:, [0, 2, 1]]) * L.face_normals(v, f)).sum(-1)).mean()
    assert math.isclose(float(flipped), 2.0, rel_tol=1e-6)


def test_style_loss_gradient_matches_finite_differences():
    v, f = _tri_mesh()
    t = v.clone()
    t[3, 2] = -0.3
    x = v.clone().double().requires_grad_(True)
    L.style_loss(x, t.double(), f).backward()
    eps = 1e-6
    for i, j in [(3, 2), (1, 0), (2, 1)]:
        p, m = v.clone().double(), v.clone().double()
        p[i, j] += eps
        m[i, j] -= eps
        fd = (L.style_loss(p, t.double(), f) - L.style_loss(m, t.double(), f)) / (2 * eps)
        assert abs(float(fd) - float(x.grad[i, j])) < 1e-6


def _renders(seed, n=2, h=16):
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


def test_geometric_embedding_deterministic_linear_and_level_balanced():
    r1, r2 = _renders(0), _renders(1)
    e1 = L.geometric_embedding(r1, levels=3)
    assert torch.equal(e1, L.geometric_embedding(r1, levels=3))
    # it is a linear map of the images (blur + decimate + scale): E(a r1 + b r2) = a E1 + b E2
    mix = [{k: 0.3 * a[k] + 0.7 * b[k] for k in a} for a, b in zip(r1, r2)]
    e_mix = L.geometric_embedding(mix, levels=3)
    assert torch.allclose(e_mix, 0.3 * e1 + 0.7 * L.geometric_embedding(r2, levels=3), atol=1e-5)
    # constant images: each level block has |block|^2 = mean(x^2) whatever its resolution:
    # mask 1 per level, unit normals 1/3 per level -> 3 levels * (1 + 1/3) = 4
    const = [{"normals": torch.ones(16, 16, 3) / math.sqrt(3), "mask": torch.ones(16, 16, 1)}]
    e = L.geometric_embedding(const, levels=3)
    assert abs(float((e**2).sum()) - 4.0) < 1e-4


def test_embedding_losses_zero_at_their_optimum_and_in_equals_across():
    eT, eI, eS = torch.randn(50), torch.randn(50), torch.randn(50)
    e_t = eS + (eT - eI)  # D_T(z_s) = D_S(z_s) + the exemplar's style direction
    assert float(L.across_loss(eT, eI, e_t, eS)) < 1e-10
    assert float(L.in_loss(eT, eI, e_t, eS)) < 1e-10
    x = torch.randn(50)
    assert math.isclose(
        float(L.across_loss(eT, eI, x, eS)), float(L.in_loss(eT, eI, x, eS)), rel_tol=1e-5
    )
    assert math.isclose(
        float(L.embedding_loss(eT, eI, n_views=2)), float(((eT - eI) ** 2).sum() / 2), rel_tol=1e-6
    )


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
