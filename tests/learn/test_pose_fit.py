"""The test-time pose fit recovers a perturbed pose of an asymmetric object from its mask."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.ndimage import binary_closing, binary_fill_holes

from egophi.learn.evaluate.pose_fit import FitConfig, fit_pose, so3_exp, surface_samples
from egophi.learn.model.symmetry import axis_rotation

FAST = dict(iterations=120, surface_points=800, mask_pixels=400)
K = np.array([[120.0, 0.0, 63.5], [0.0, 120.0, 63.5], [0.0, 0.0, 1.0]])


def _l_shape():
    a = trimesh.creation.box((0.12, 0.05, 0.04))
    b = trimesh.creation.box((0.04, 0.09, 0.04))
    b.apply_translation((0.04, 0.07, 0.0))
    m = trimesh.util.concatenate([a, b])
    faces = np.vstack([m.faces, [[0, 0, 1]]])  # plus one degenerate (zero-area) face
    return np.asarray(m.vertices), faces, m


def _frame(seed=0):
    T, faces, mesh = _l_shape()
    rng = np.random.default_rng(seed)
    R = axis_rotation(rng.normal(size=3), 2.0)
    centre = np.array([0.01, -0.02, 0.45])
    t = centre - R @ T.mean(0)
    pts = trimesh.sample.sample_surface(mesh, 60000, seed=seed)[0] @ R.T + t
    uv = np.rint(pts[:, :2] / pts[:, 2:] * 120.0 + 63.5).astype(int)
    mask = np.zeros((128, 128), bool)
    mask[uv[:, 1], uv[:, 0]] = True
    mask = binary_fill_holes(binary_closing(mask, iterations=2))
    # a "hand": 40 points on the posed surface marked in contact, 200 others 3 cm off it
    on = trimesh.sample.sample_surface(mesh, 40, seed=seed + 1)[0] @ R.T + t
    off = trimesh.sample.sample_surface(mesh, 200, seed=seed + 2)[0] @ R.T + t + [0.0, 0.0, -0.03]
    hand = np.vstack([on, off])
    contact = np.r_[np.ones(40), np.zeros(200)]
    return T, faces, R, t, mask, hand, contact


def _mpv(T, R, t, R2, t2):
    return np.linalg.norm((T @ R.T + t) - (T @ R2.T + t2), axis=1).mean() * 1000


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_fit_recovers_a_perturbed_pose(dtype):
    T, faces, R, t, mask, hand, contact = _frame()
    R0 = axis_rotation([0.4, 1.0, -0.3], np.deg2rad(12.0)) @ R
    c0 = (T.mean(0) @ R.T + t) + [0.012, -0.008, 0.025]
    start = _mpv(T, R, t, R0, c0 - R0 @ T.mean(0))
    res = fit_pose(T.astype(dtype), faces, K.astype(dtype), mask, [hand.astype(dtype)], [contact],
                   R0.astype(dtype), c0.astype(dtype), FitConfig(**FAST))
    after = _mpv(T, R, t, res.R, res.t)
    assert start > 25 and after < 6.0, (start, after)
    assert np.allclose(res.verts, T @ res.R.T + res.t, atol=1e-6)
    assert np.allclose(res.R @ res.R.T, np.eye(3), atol=1e-6) and res.energy["contact"] < 1.0


def test_fit_needs_a_mask_and_a_mesh_with_area():
    T, faces, R, t, mask, hand, contact = _frame()
    with pytest.raises(ValueError, match="empty object mask"):
        fit_pose(T, faces, K, np.zeros_like(mask), [hand], [contact], R, T.mean(0))
    with pytest.raises(ValueError, match="no area"):
        surface_samples(T, np.array([[0, 0, 1], [2, 2, 2]]), 10, np.random.default_rng(0))
    pts, nrm = surface_samples(T, faces, 50, np.random.default_rng(0))
    assert pts.shape == nrm.shape == (50, 3) and np.allclose(np.linalg.norm(nrm, axis=1), 1.0)


def test_fit_without_hands_still_moves_towards_the_mask():
    T, faces, R, t, mask, _, _ = _frame(seed=3)
    c_true = T.mean(0) @ R.T + t
    c0 = c_true + [0.02, 0.015, 0.0]  # shifted in the image plane
    res = fit_pose(T, faces, K, mask, [], [], R, c0, FitConfig(**FAST))
    assert np.linalg.norm(res.verts.mean(0) - c_true) < 0.5 * np.linalg.norm(c0 - c_true)


def test_so3_exp_is_finite_and_exact_at_zero():
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    R = so3_exp(w)
    R.sum().backward()
    assert torch.equal(R.detach(), torch.eye(3, dtype=torch.float64)) and torch.isfinite(w.grad).all()
    # d/dw of R[1,0] - R[0,1] at 0 is 2 along z: a rotation can leave the start
    w2 = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    R2 = so3_exp(w2)
    (R2[1, 0] - R2[0, 1]).backward()
    assert torch.allclose(w2.grad, torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64))
    v = torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64)
    assert np.allclose(so3_exp(v).numpy(), axis_rotation(v.numpy(), float(v.norm())), atol=1e-12)


def test_zero_iterations_scores_the_start_pose():
    """iterations=0 keeps the start pose and returns its energy (the true pose scores lower
    than a pose pushed 15 % along the depth)."""
    T, faces, R, t, mask, hand, contact = _frame()
    c = T.mean(0) @ R.T + t
    cfg = FitConfig(**{**FAST, "iterations": 0})
    at_truth = fit_pose(T, faces, K, mask, [hand], [contact], R, c, cfg)
    assert np.allclose(at_truth.R, R) and np.allclose(at_truth.verts.mean(0), c)
    farther = fit_pose(T, faces, K, mask, [hand], [contact], R, c * 1.15, cfg)
    assert farther.energy["total"] > at_truth.energy["total"]
