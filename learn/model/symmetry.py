"""Object symmetries and the symmetry-aware pose error (MPV-S) beside the plain MPV.

MPV compares vertex `i` of the prediction with vertex `i` of the truth, so a cube turned by
90 degrees (which looks exactly the same) scores ~50 mm. MPV-S forgives such turns: it is the
smallest MPV over the object's symmetries, the way BOP's MSSD treats symmetric objects.

A *symmetry* here is a rotation `S` about the template centroid `c` that maps the vertex set
onto itself: the mean distance from each turned vertex `(v - c) S^T + c` to its nearest template
vertex is at most `tol_m` (default 3 mm, about a pixel at 0.5 m in a 128 px image). Candidates
are turns about each template axis (x, y, z) and each principal axis, in `step_deg` steps,
alone and after a half-turn about another of those axes; the identity is always included.
It is a search over that finite candidate set, not a proof of the full symmetry group.

`spin_floor_mm` is the MPV that any estimator is left with when an object's turns about one
axis cannot be seen and the data draws that turn uniformly (synth draws a uniform yaw about z).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_TOL_M = 0.003
DEFAULT_STEP_DEG = 1.0


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3,3) rotation by `angle` (rad) about the unit `axis` (Rodrigues)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _axes(centred: np.ndarray) -> np.ndarray:
    """Template axes and principal axes, duplicates dropped: (A,3) unit vectors."""
    _, vecs = np.linalg.eigh(centred.T @ centred)
    out: list[np.ndarray] = []
    for a in [*np.eye(3), *vecs.T]:
        if all(abs(float(a @ b)) < 0.999 for b in out):
            out.append(a / np.linalg.norm(a))
    return np.stack(out)


def _candidates(axes: np.ndarray, step_deg: float) -> np.ndarray:
    angles = np.deg2rad(np.arange(step_deg, 360.0 - 1e-9, step_deg))
    spins = [axis_rotation(a, t) for a in axes for t in angles]
    flips = [axis_rotation(a, np.pi) for a in axes]
    return np.stack(spins + [s @ f for f in flips for s in spins] + flips)


def symmetry_rotations(template: np.ndarray, tol_m: float = DEFAULT_TOL_M,
                       step_deg: float = DEFAULT_STEP_DEG, max_points: int = 1500) -> np.ndarray:
    """The template's symmetries (see the module docstring): (G,3,3), identity first.

    Args:
      template: (V,3) vertices, metres.
      tol_m: largest mean distance of a turned vertex to the nearest template vertex.
      step_deg: angle step of the candidate turns.
      max_points: vertices tested (an evenly strided subset of larger meshes).
    """
    v = np.asarray(template, np.float64)
    centred = v - v.mean(0)
    pts = centred[:: max(1, len(centred) // max_points)]
    tree = cKDTree(centred)
    cands = _candidates(_axes(centred), step_deg)
    probe = pts[:: max(1, len(pts) // 100)]
    keep = [np.eye(3)]
    for S in cands:  # a cheap test on ~100 points first, then all of them
        if tree.query(probe @ S.T)[0].mean() > 2.0 * tol_m:
            continue
        if (tree.query(pts @ S.T)[0].mean() <= tol_m
                and min(np.abs(S - K).max() for K in keep) > 1e-6):  # compositions repeat
            keep.append(S)
    return np.stack(keep)


def mpv_sym_mm(pred_verts: np.ndarray, gt_rot: np.ndarray, gt_trans: np.ndarray,
               template: np.ndarray, symmetries: np.ndarray) -> np.ndarray:
    """(B,) smallest MPV (mm) of the predictions over the symmetric copies of the truth.

    Args:
      pred_verts: (B,V,3) predicted vertices, metres.
      gt_rot, gt_trans: (B,3,3), (B,3) true pose (`verts = template R^T + t`).
      template: (B,V,3) or (V,3) template vertices.
      symmetries: (G,3,3) from `symmetry_rotations` (identity included).
    """
    pred = np.asarray(pred_verts, np.float64)
    T = np.broadcast_to(np.asarray(template, np.float64), pred.shape)
    c = T.mean(1, keepdims=True)
    R = np.asarray(gt_rot, np.float64)
    t = np.asarray(gt_trans, np.float64)[:, None]
    best = np.full(len(pred), np.inf)
    for S in np.asarray(symmetries, np.float64):
        turned = (T - c) @ S.T + c                       # the symmetric copy of the template
        gt = turned @ R.transpose(0, 2, 1) + t
        best = np.minimum(best, np.linalg.norm(pred - gt, axis=-1).mean(-1))
    return best * 1000.0


def spin_floor_mm(template: np.ndarray, axis=(0.0, 0.0, 1.0), tol_m: float = DEFAULT_TOL_M,
                  step_deg: float = 0.5) -> tuple[float, int]:
    """MPV (mm) left to an estimator that cannot see turns about `axis` drawn uniformly.

    The turns about `axis` (through the centroid) that leave the template within `tol_m` of
    itself look the same, so the truth is uniform over them given the estimate; the floor is
    the mean MPV over them. Returns (floor, number of such turns out of 360 / step_deg).
    """
    v = np.asarray(template, np.float64)
    centred = v - v.mean(0)
    tree = cKDTree(centred)
    turns = [axis_rotation(np.asarray(axis), a)
             for a in np.deg2rad(np.arange(0.0, 360.0, step_deg))]
    same = [S for S in turns if tree.query(centred @ S.T)[0].mean() <= tol_m]
    floor = np.mean([np.linalg.norm(centred @ S.T - centred, axis=1).mean() for S in same])
    return float(floor * 1000.0), len(same)
