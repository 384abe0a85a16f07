"""6D rotation representation and geodesic distance on known rotations."""

import math

import pytest
import torch

from egophi.learn.model.rotation6d import (
    geodesic_distance,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)

_TOL = 1e-5


def _rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=torch.Generator().manual_seed(seed),
                                       dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    return q * torch.det(q)[:, None, None]  # flip improper ones to det +1


def test_round_trip_matrix_6d_matrix():
    R = _random_rotations(64)
    back = rotation_6d_to_matrix(matrix_to_rotation_6d(R))
    assert torch.allclose(back, R, atol=1e-12)


def test_arbitrary_6d_gives_proper_rotation():
    d6 = torch.randn(128, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    R = rotation_6d_to_matrix(d6)
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    assert torch.allclose(R.transpose(1, 2) @ R, eye, atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(128, dtype=torch.float64), atol=1e-12)
    # Gram-Schmidt keeps the first column's direction.
    a1 = d6[:, :3] / d6[:, :3].norm(dim=-1, keepdim=True)
    assert torch.allclose(R[:, :, 0], a1, atol=1e-12)


def test_identity_6d():
    R = rotation_6d_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))
    assert torch.allclose(R, torch.eye(3))


def test_geodesic_known_angles():
    eye = torch.eye(3, dtype=torch.float64)
    assert geodesic_distance(eye, _rot_z(math.pi / 2)).item() == pytest.approx(math.pi / 2,
                                                                                abs=_TOL)
    assert geodesic_distance(_rot_z(0.3), _rot_z(-0.4)).item() == pytest.approx(0.7, abs=_TOL)
    flip_x = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    assert geodesic_distance(eye, flip_x).item() == pytest.approx(math.pi, abs=1e-3)
    assert geodesic_distance(eye, eye).item() < 1e-3


def test_geodesic_symmetric_and_invariant():
    a, b, c = _random_rotations(32, 2), _random_rotations(32, 3), _random_rotations(32, 4)
    d = geodesic_distance(a, b)
    assert torch.allclose(d, geodesic_distance(b, a), atol=1e-9)
    assert torch.allclose(d, geodesic_distance(c @ a, c @ b), atol=1e-6)


def test_geodesic_gradient_finite_at_identity():
    d6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], requires_grad=True)
    geodesic_distance(rotation_6d_to_matrix(d6), torch.eye(3)).backward()
    assert torch.isfinite(d6.grad).all()
