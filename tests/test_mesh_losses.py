"""Known values of the registered mesh losses (`losses/mesh.py`) on hand-made meshes."""

import math

import pytest
import torch

from drlab.losses.mesh import normal_cosine_loss


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)


def test_normal_cosine_is_one_minus_the_cosine_of_the_face_normals():
    """0 for the same mesh; 1 - cos(theta) for a triangle turned by theta about an axis in its
    plane (2 when turned over, theta = pi); the mean over faces and over a batch of meshes."""
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.3]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    assert float(normal_cosine_loss(v, v, f)) == pytest.approx(0.0, abs=1e-12)
    tri = v[:3]
    one = torch.tensor([[0, 1, 2]])
    for theta in (0.3, 1.2, math.pi):
        turned = (tri - tri.mean(0)) @ _rot_x(theta).T + tri.mean(0)
        got = float(normal_cosine_loss(turned, tri, one))
        assert got == pytest.approx(1.0 - math.cos(theta), abs=1e-9), theta
    # the mean over faces: one face turned by pi (loss 2), one kept (0)
    pair = torch.cat([tri, tri + torch.tensor([3.0, 0, 0], dtype=torch.float64)])
    f2 = torch.tensor([[0, 1, 2], [3, 4, 5]])
    pred = pair.clone()
    pred[:3] = (tri - tri.mean(0)) @ _rot_x(math.pi).T + tri.mean(0)
    assert float(normal_cosine_loss(pred, pair, f2)) == pytest.approx(1.0, abs=1e-9)
    batch = torch.stack([pair, pred])
    out = normal_cosine_loss(batch, pair, f2)
    assert float(out) == pytest.approx(0.5, abs=1e-9)  # (0 + 1) / 2 over the batch's faces
