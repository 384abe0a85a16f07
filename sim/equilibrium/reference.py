"""Float64 CPU reference of `egophi.sim.equilibrium.solver`: the same two-phase problem, per frame,
with cvxpy and the Clarabel interior-point solver (second-order cones, no linearization).

Needs the test extra (`pip install egophi[test]`: cvxpy, clarabel). Slow (one conic solve per
phase and frame): for tests and for measuring the JAX solver's error.
"""

from __future__ import annotations

import numpy as np


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _wrench_matrix(r: np.ndarray) -> np.ndarray:
    """(6, 3N): forces stacked per contact -> (sum f, sum r x f)."""
    return np.concatenate([np.tile(np.eye(3), (1, len(r))),
                           np.concatenate([_skew(ri) for ri in r], axis=1)])


def _cones(cp, f, normals, mu):
    cons = []
    for i, n in enumerate(normals):
        fi = f[3 * i:3 * i + 3]
        fn = n @ fi
        cons.append(cp.SOC(mu[i] * fn, fi - cp.multiply(n, fn)))
    return cons


def solve_frame_reference(points, normals, penalty, wrench, mu=0.5, eta: float = 1e-3,
                          feasible_tol: float = 1e-4) -> dict:
    """Solve one frame (only real contacts: no mask) in float64.

    Args:
      points: (N,3) contact points relative to the centre of mass, m.
      normals: (N,3) unit normals into the object.
      penalty: (N,3) penalty forces on the object, N.
      wrench: (6,) required (F, tau).
      mu: scalar or (N,) friction coefficients.
      eta: tie-break weight (as `SolverOptions.eta`).
      feasible_tol: relative residual below which the frame counts as balanced.

    Returns:
      dict with `forces` (N,3), `scale`, `residual` (6,), `feasible` (as `equilibrium.solve`).
    """
    import cvxpy as cp

    points, normals, penalty = (np.asarray(a, np.float64) for a in (points, normals, penalty))
    wrench = np.asarray(wrench, np.float64)
    N = len(points)
    mu = np.broadcast_to(np.asarray(mu, np.float64), (N,))
    if N == 0:
        return {"forces": np.zeros((0, 3)), "scale": 0.0, "residual": wrench, "feasible": False}
    L = max(float(np.sqrt(np.mean(np.sum(points ** 2, -1)))), 1e-3)
    Fs = max(np.linalg.norm(wrench[:3]) + np.linalg.norm(wrench[3:]) / L, 1e-9)
    r = points / L
    b = np.concatenate([wrench[:3], wrench[3:] / L]) / Fs
    ptot = float(np.linalg.norm(penalty, axis=-1).sum())
    p = penalty / ptot if ptot > 0 else np.zeros_like(penalty)

    A = _wrench_matrix(r)
    f1 = cp.Variable(3 * N)
    cp.Problem(cp.Minimize(0.5 * cp.sum_squares(A @ f1 - b) + 0.5e-9 * cp.sum_squares(f1)),
               _cones(cp, f1, normals, mu)).solve(solver=cp.CLARABEL)
    achieved1 = A @ np.asarray(f1.value)
    feasible1 = np.linalg.norm(b - achieved1) <= feasible_tol * np.linalg.norm(b)
    if not feasible1:  # as the JAX solver: an unbalanced frame keeps phase 1's forces
        forces = np.asarray(f1.value).reshape(N, 3) * Fs
        residual = wrench - np.concatenate([forces.sum(0), np.cross(points, forces).sum(0)])
        return {"forces": forces, "scale": 0.0, "residual": residual, "feasible": False}
    b2 = b
    f, s = cp.Variable(3 * N), cp.Variable()
    objective = 0.5 * cp.sum_squares(f - s * p.reshape(-1)) + 0.5 * eta * cp.sum_squares(f)
    cp.Problem(cp.Minimize(objective), [A @ f == b2, s >= 0, *_cones(cp, f, normals, mu)]
               ).solve(solver=cp.CLARABEL)
    forces = np.asarray(f.value).reshape(N, 3) * Fs
    residual = wrench - np.concatenate([forces.sum(0), np.cross(points, forces).sum(0)])
    rel = np.sqrt(np.sum(residual[:3] ** 2) + np.sum((residual[3:] / L) ** 2)) / Fs
    return {"forces": forces, "scale": float(s.value) * Fs / ptot if ptot > 0 else 0.0,
            "residual": residual, "feasible": bool(rel <= feasible_tol)}
