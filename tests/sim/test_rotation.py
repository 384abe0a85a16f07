"""Rotation conversions: against scipy, round trips, small angles, and finite JAX gradients."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egophi.sim.core.rotation import (
    axis_angle_to_matrix,
    axis_angle_to_matrix_jax,
    matrix_to_axis_angle,
    matrix_to_axis_angle_jax,
)

_TOL = 1e-12


def _random_aa(n, seed=0, max_angle=np.pi):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


def test_matches_scipy_and_is_orthonormal():
    aa = _random_aa(500)
    r = axis_angle_to_matrix(aa)
    np.testing.assert_allclose(r, Rotation.from_rotvec(aa).as_matrix(), atol=_TOL)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape),
                               atol=_TOL)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=_TOL)


def test_small_angles_use_exact_series():
    for angle in (0.0, 1e-12, 1e-8, 1e-5, 9.99e-4, 1.001e-3, 1e-2):
        aa = np.array([[0.3, -0.5, 0.81]]) / np.linalg.norm([0.3, -0.5, 0.81]) * angle
        np.testing.assert_allclose(axis_angle_to_matrix(aa), Rotation.from_rotvec(aa).as_matrix(),
                                   atol=1e-15)


def test_batch_shapes_and_float32():
    aa = _random_aa(24).reshape(2, 3, 4, 3).astype(np.float32)
    r = axis_angle_to_matrix(aa)
    assert r.shape == (2, 3, 4, 3, 3) and r.dtype == np.float32
    assert matrix_to_axis_angle(r).shape == (2, 3, 4, 3)
    with pytest.raises(ValueError):
        axis_angle_to_matrix(np.zeros((4, 2)))
    with pytest.raises(ValueError):
        matrix_to_axis_angle(np.zeros((4, 3)))


def test_round_trip_including_near_pi_and_identity():
    aa = np.concatenate([
        _random_aa(300, seed=1),
        _random_aa(50, seed=2) / np.linalg.norm(_random_aa(50, seed=2), axis=1, keepdims=True)
        * (np.pi - 1e-7),
        _random_aa(20, seed=3, max_angle=1e-9),
        np.zeros((1, 3)),
    ])
    back = matrix_to_axis_angle(axis_angle_to_matrix(aa))
    np.testing.assert_allclose(axis_angle_to_matrix(back), axis_angle_to_matrix(aa), atol=1e-12)
    # Away from π the vector itself comes back (at π, aa and -aa are the same rotation).
    ok = np.linalg.norm(aa, axis=1) < 3.0
    np.testing.assert_allclose(back[ok], aa[ok], atol=1e-10)
    assert np.all(np.linalg.norm(back, axis=1) <= np.pi + 1e-12)


def test_jax_twins_match_numpy():
    import jax

    aa = _random_aa(200, seed=4)
    to_m, to_aa = jax.jit(axis_angle_to_matrix_jax), jax.jit(matrix_to_axis_angle_jax)
    np.testing.assert_allclose(np.asarray(to_m(aa.astype(np.float32))),
                               axis_angle_to_matrix(aa), atol=2e-6)
    r = axis_angle_to_matrix(aa)
    np.testing.assert_allclose(np.asarray(to_aa(r.astype(np.float32))),
                               matrix_to_axis_angle(r), atol=2e-5)


def test_jax_gradients_finite_at_zero_and_match_finite_differences():
    import jax
    import jax.numpy as jnp

    def f(v):
        return jnp.sum(axis_angle_to_matrix_jax(v) * jnp.arange(9.0).reshape(3, 3))

    grad = jax.jit(jax.grad(f))
    g0 = np.asarray(grad(jnp.zeros(3)))
    assert np.all(np.isfinite(g0))
    # dR/daa at 0 is the skew map: d/da_k Σ W ∘ [a]× = W[2,1]-W[1,2], W[0,2]-W[2,0], W[1,0]-W[0,1].
    w = np.arange(9.0).reshape(3, 3)
    np.testing.assert_allclose(g0, [w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]],
                               atol=1e-6)
    jac0 = np.asarray(jax.jit(jax.jacobian(axis_angle_to_matrix_jax))(jnp.zeros(3)))
    assert np.all(np.isfinite(jac0))
    # Elsewhere (float64 via numpy finite differences of the numpy version).
    v = np.array([0.3, -0.2, 0.5])
    g = np.asarray(grad(jnp.asarray(v, jnp.float32)))
    eps = 1e-6
    fd = [(np.sum(axis_angle_to_matrix(v + eps * e) * w) - np.sum(axis_angle_to_matrix(v - eps * e)
          * w)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4)
    ginv = np.asarray(jax.jit(jax.jacobian(matrix_to_axis_angle_jax))(jnp.eye(3)))
    assert np.all(np.isfinite(ginv))
