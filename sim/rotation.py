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


def _skew_np(v: np.ndarray) -> np.ndarray:
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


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
    theta2 = np.sum(aa * aa, axis=-1)
    small = theta2 < _SMALL_THETA2
    safe2 = np.where(small, 1.0, theta2)
    theta = np.sqrt(safe2)
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, np.sin(theta) / theta)
    series_b = 0.5 - theta2 / 24.0 + theta2**2 / 720.0
    b = np.where(small, series_b, 2.0 * np.sin(0.5 * theta) ** 2 / safe2)
    k = _skew_np(aa)
    eye = np.eye(3, dtype=aa.dtype)
    out = eye + a[..., None, None] * k + b[..., None, None] * (k @ k)
    return out.astype(aa.dtype, copy=False)


def _matrix_to_quaternion_np(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → (..., 4) unit quaternions (w, x, y, z) with w ≥ 0 (Shepperd's method)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate numerators; pick the one with the largest |component| for stability.
    cand = np.stack(
        [
            np.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                      m[..., 1, 0] - m[..., 0, 1]], axis=-1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                      m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], axis=-1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                      1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], axis=-1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                      m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4 components)
    diag = np.stack([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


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
    q = _matrix_to_quaternion_np(m)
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
    theta2 = jnp.sum(aa * aa, axis=-1)
    small = theta2 < _SMALL_THETA2
    # Double-where: the unused branch must see a safe θ² so its gradient is not NaN.
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, jnp.sin(theta) / theta)
    series_b = 0.5 - theta2 / 24.0 + theta2**2 / 720.0
    b = jnp.where(small, series_b, 2.0 * jnp.sin(0.5 * theta) ** 2 / safe2)
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )
    eye = jnp.eye(3, dtype=aa.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def matrix_to_axis_angle_jax(m):
    """JAX twin of `matrix_to_axis_angle` (angle in [0, π]); gradients finite at identity.

    Args:
      m: (..., 3, 3) rotation matrices.

    Returns:
      (..., 3) axis-angle vectors (jax array).
    """
    import jax.numpy as jnp

    m = jnp.asarray(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    cand = jnp.stack(
        [
            jnp.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                       m[..., 1, 0] - m[..., 0, 1]], axis=-1),
            jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                       m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], axis=-1),
            jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                       1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], axis=-1),
            jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                       m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )
    diag = jnp.stack([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    q = jnp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < 1e-14
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    factor = jnp.where(small, 2.0 / w - (2.0 / 3.0) * n2 / w**3, 2.0 * jnp.arctan2(n, w) / n)
    return v * factor[..., None]
