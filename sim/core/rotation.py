"""Axis-angle <-> rotation matrix conversions in numpy (float64) and JAX.

Rodrigues' formula ``R = I + A(θ) K + B(θ) K²`` with ``K = [aa]×`` (the skew matrix of the
*unnormalized* axis-angle vector), ``A = sin θ / θ`` and ``B = (1 - cos θ) / θ²``. Near θ = 0 both
coefficients switch to their Taylor series, so the result is exact to rounding everywhere and the
JAX version has finite derivatives at ``aa = 0`` (``d R / d aa = [·]×`` there). This differs from
smplx's ``batch_rodrigues``, which adds 1e-8 to the vector before normalizing (an O(1e-8) rad
perturbation); we keep the exact map so float64 references agree to rounding.

The inverse goes through a unit quaternion (Shepperd's method: pivot on the largest of
``w, x, y, z``), which is stable near θ = π where the ``(R - Rᵀ)/2 sin θ`` formula breaks down.
Returned vectors have angle in ``[0, π]``.
"""

from __future__ import annotations

import numpy as np

# Below this θ² the Taylor series (to θ⁴) is exact to float64 rounding (the first omitted term of
# A is θ⁶/5040 ≈ 2e-22 at θ² = 1e-6); above it 1 - cos θ is computed as 2 sin²(θ/2), which has no
# cancellation.
_SMALL_THETA2 = 1e-6


def _skew(xp, v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = xp.zeros_like(x)
    return xp.stack(
        [
            xp.stack([zero, -z, y], axis=-1),
            xp.stack([z, zero, -x], axis=-1),
            xp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def _rodrigues(xp, aa):
    """Rotation matrices of axis-angle vectors; series near 0 and a safe θ² in the unused
    branch (double where), so JAX gradients stay finite at aa = 0."""
    theta2 = xp.sum(aa * aa, axis=-1)
    small = theta2 < _SMALL_THETA2
    safe2 = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(safe2)
    a = xp.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, xp.sin(theta) / theta)
    series_b = 0.5 - theta2 / 24.0 + theta2**2 / 720.0
    b = xp.where(small, series_b, 2.0 * xp.sin(0.5 * theta) ** 2 / safe2)
    k = _skew(xp, aa)
    eye = xp.eye(3, dtype=aa.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rotation matrices from axis-angle vectors (Rodrigues).

    Args:
      aa: (..., 3) axis-angle vectors (unit axis times angle in radians).

    Returns:
      (..., 3, 3) rotation matrices, in the dtype of `aa` (float64 for integer input).

    Raises:
      ValueError: if the last axis of `aa` is not 3.
    """
    aa = np.asarray(aa)
    if aa.shape[-1:] != (3,):
        raise ValueError(f"axis-angle needs a last axis of 3, got shape {aa.shape}")
    if not np.issubdtype(aa.dtype, np.floating):
        aa = aa.astype(np.float64)
    out = _rodrigues(np, aa)
    return out.astype(aa.dtype, copy=False)


def _matrix_to_quaternion(xp, m):
    """(..., 3, 3) → (..., 4) unit quaternions (w, x, y, z) with w ≥ 0 (Shepperd's method);
    `xp` is numpy or jax.numpy."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate numerators; pick the one with the largest |component| for stability.
    cand = xp.stack(
        [
            xp.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                      m[..., 1, 0] - m[..., 0, 1]], axis=-1),
            xp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                      m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], axis=-1),
            xp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                      1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], axis=-1),
            xp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                      m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4 components)
    diag = xp.stack([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = xp.argmax(diag, axis=-1)
    q = xp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    return xp.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """Axis-angle vectors from rotation matrices.

    Args:
      m: (..., 3, 3) rotation matrices.

    Returns:
      (..., 3) axis-angle vectors with angle in [0, π].

    Raises:
      ValueError: if the trailing shape is not (3, 3).
    """
    m = np.asarray(m)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices need trailing shape (3, 3), got {m.shape}")
    if not np.issubdtype(m.dtype, np.floating):
        m = m.astype(np.float64)
    q = _matrix_to_quaternion(np, m)
    w, v = q[..., 0], q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    small = n < 1e-7
    safe_n = np.where(small, 1.0, n)
    # θ = 2 atan2(|v|, w); aa = v θ / |v|, whose limit for |v| → 0 is 2 v / w.
    factor = np.where(small, 2.0 / w - (2.0 / 3.0) * n**2 / w**3, 2.0 * np.arctan2(n, w) / safe_n)
    return (v * factor[..., None]).astype(m.dtype, copy=False)


# --------------------------------------------------------------------------------------- JAX


def axis_angle_to_matrix_jax(aa):
    """JAX twin of `axis_angle_to_matrix`: jit-able, with finite gradients at aa = 0.

    Args:
      aa: (..., 3) axis-angle vectors (jax or numpy array).

    Returns:
      (..., 3, 3) rotation matrices (jax array, dtype of `aa`).
    """
    import jax.numpy as jnp

    aa = jnp.asarray(aa)
    return _rodrigues(jnp, aa)


def matrix_to_axis_angle_jax(m):
    """JAX twin of `matrix_to_axis_angle` (angle in [0, π]); gradients finite at identity.

    Args:
      m: (..., 3, 3) rotation matrices.

    Returns:
      (..., 3) axis-angle vectors (jax array).
    """
    import jax.numpy as jnp

    m = jnp.asarray(m)
    q = _matrix_to_quaternion(jnp, m)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < 1e-14
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    factor = jnp.where(small, 2.0 / w - (2.0 / 3.0) * n2 / w**3, 2.0 * jnp.arctan2(n, w) / n)
    return v * factor[..., None]
