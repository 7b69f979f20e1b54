"""`framework.geometry.indexing.take_rows`: x[idx], values and gradients bit for bit."""

import torch

from drlab.framework.geometry.indexing import take_rows


def test_take_rows_equals_advanced_indexing_with_the_same_gradient_bits():
    g = torch.Generator().manual_seed(4)
    for shape, idx_shape in (((50, 3), (700,)), ((50,), (40, 3)), ((9, 2, 4), (5, 6))):
        x = torch.randn(*shape, generator=g, requires_grad=True)
        idx = torch.randint(0, shape[0], idx_shape, generator=g)  # many repeats
        got, want = take_rows(x, idx), x[idx]
        assert got.shape == want.shape and torch.equal(got, want)
        w = torch.randn(want.shape, generator=g)
        (ga,) = torch.autograd.grad((got * w).sum(), x)
        (gb,) = torch.autograd.grad((want * w).sum(), x)
        assert torch.equal(ga, gb)  # the rows' contributions added in the same order
    # along dim -2 (batched vertices and faces): vertices[..., faces, :]
    v = torch.randn(4, 50, 3, generator=g, requires_grad=True)
    f = torch.randint(0, 50, (70, 3), generator=g)
    got, want = take_rows(v, f, dim=-2), v[..., f, :]
    assert got.shape == (4, 70, 3, 3) and torch.equal(got, want)
    w = torch.randn(want.shape, generator=g)
    (ga,) = torch.autograd.grad((got * w).sum(), v)
    (gb,) = torch.autograd.grad((want * w).sum(), v)
    assert torch.equal(ga, gb)
