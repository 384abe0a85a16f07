# ruff: noqa: F722  (jaxtyping shape strings such as "B V 3" are not forward references)
"""Continuous 6D rotation representation (Zhou et al., CVPR 2019) and geodesic distance.

The 6D vector holds the first two *columns* of the rotation matrix, `(a1, a2)`; the matrix is
recovered by Gram-Schmidt: `b1 = a1 / |a1|`, `b2 = normalize(a2 - (b1 . a2) b1)`,
`b3 = b1 x b2`, `R = [b1 b2 b3]` (columns).
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

_EPS = 1e-8


def rotation_6d_to_matrix(d6: Float[Tensor, "*batch 6"]) -> Float[Tensor, "*batch 3 3"]:
    """6D representation -> rotation matrix (Gram-Schmidt on two columns).

    Args:
      d6: `(..., 6)` = first column (3) then second column (3), any scale.

    Returns:
      `(..., 3, 3)` proper rotation matrices.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(matrix: Float[Tensor, "*batch 3 3"]) -> Float[Tensor, "*batch 6"]:
    """Rotation matrix -> 6D representation (its first two columns).

    Args:
      matrix: `(..., 3, 3)` rotation matrices.

    Returns:
      `(..., 6)`; `rotation_6d_to_matrix` inverts it exactly for rotations.
    """
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


def geodesic_distance(r1: Float[Tensor, "*batch 3 3"], r2: Float[Tensor, "*batch 3 3"],
                      eps: float = 1e-7) -> Float[Tensor, "*batch"]:
    """Angle (radians, in [0, pi]) of the relative rotation `r1^T r2`.

    The cosine is clamped to `[-1 + eps, 1 - eps]` so that `acos` has a finite gradient at
    identical rotations (the distance there is `acos(1 - eps)`, about 4.5e-4 rad for 1e-7).

    Args:
      r1, r2: `(..., 3, 3)` rotation matrices.
      eps: clamp margin of the cosine.

    Returns:
      `(...)` angles.
    """
    trace = (r1 * r2).sum(dim=(-2, -1))  # trace(r1^T r2) without forming the product
    cos = ((trace - 1.0) * 0.5).clamp(-1.0 + eps, 1.0 - eps)
    return torch.acos(cos)
