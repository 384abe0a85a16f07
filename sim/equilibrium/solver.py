"""Contact forces that balance the object: a batched, differentiable friction-cone QP in JAX.

Per frame, given contacts i (position `r_i` relative to the centre of mass, unit inward normal
`n_i`, penalty force `p_i` on the object) and the required wrench `(F, tau)`
(`egophi.sim.equilibrium.dynamics`), find forces `f_i` on the object, in two lexicographic phases:

1. *Best achievable wrench*: `min ||F - sum f_i||^2 + ||(tau - sum r_i x f_i) / L||^2` over
   `f_i` in the friction cones (`L`: the frame's RMS contact radius). Zero iff the frame can be
   balanced; otherwise its minimiser is the closest wrench the contacts can exert, and
   `residual = required - achieved` is stored.
2. *Closest to the penalty shape*: `min sum |f_i - s p^_i|^2 + eta |f|^2` over `f_i` in the
   cones and one free scale `s >= 0`, subject to `sum f_i = F`, `sum r_i x f_i = tau` (the
   required wrench). `p^ = p / sum |p_j|`. The small `eta` (default 1e-3, relative) picks,
   among equally close solutions (e.g. the grip force of a pinch, which the wrench does not
   determine), the one with the least total force. Phase 2 runs only on frames that can be
   balanced; the others keep phase 1's forces (a least-squares best effort, flagged).

The friction cone is the exact (circular) Coulomb cone `|f_t| <= mu f_n`, `f_n >= 0`: no
pyramid linearization. Both phases are ADMM (OSQP-style splitting `x = z`, `z` in the cones)
with the equality constraints kept exact in the x-step: its 6x6 Schur complement is formed once
per frame, so an iteration costs O(contacts). Everything is `jax.vmap`-ed over frames and
`jax.jit`-ed; padded contacts are masked out.

Gradients: `solve` is differentiable by implicit differentiation of the ADMM fixed point
(`jax.custom_vjp`): the backward pass solves the adjoint fixed-point equation
`v = g + (dT/dw)^T v` of one ADMM step `T` at the solution, so memory does not grow with the
iteration count, and the gradient is that of the exact solution, not of the unrolled iterations.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class SolverOptions:
    """ADMM settings (defaults fit forces scaled to O(1); see the module docstring).

    Attributes:
      eta: tie-break weight of the total force (relative to the penalty-shape term).
      rho1: ADMM penalty of phase 1 (relative to the largest eigenvalue of A A^T / contacts).
      rho2: ADMM penalty of phase 2.
      alpha: over-relaxation in (0, 2).
      tol: stopping tolerance on the scaled primal and dual residuals.
      max_iters: iteration cap of each phase (and of each adjoint solve).
      feasible_tol: a frame is balanced when its relative residual wrench is below this.
    """

    eta: float = 1e-3
    rho1: float = 0.3
    rho2: float = 1.0
    alpha: float = 1.6
    tol: float = 1e-7
    max_iters: int = 4000
    feasible_tol: float = 1e-4


# ---------------------------------------------------------------------------------------------
# Linear algebra of one frame (no batch axis; everything is vmapped)
# ---------------------------------------------------------------------------------------------

def _A(x, r, mask):
    """Wrench of forces x (N,3) at points r (N,3): (sum x, sum r x x) as (6,)."""
    x = x * mask[:, None]
    return jnp.concatenate([x.sum(0), jnp.cross(r, x).sum(0)])


def _At(lam, r, mask):
    """Adjoint of `_A`: (N,3) with row i = lam_F + lam_tau x r_i (masked)."""
    return (lam[None, :3] + jnp.cross(lam[None, 3:], r)) * mask[:, None]


def _gram(r, mask, apply_minv):
    """A Minv A^T (6,6) for a linear map `apply_minv` on (N,3) force fields."""
    eye = jnp.eye(6, dtype=r.dtype)
    cols = jax.vmap(lambda e: _A(apply_minv(_At(e, r, mask)), r, mask))(eye)
    return 0.5 * (cols + cols.T)


def _inv_psd(S):
    """Inverse of a symmetric PSD 6x6 S, regularized where S is rank-deficient (collinear
    contacts); the null-space part of lam = S^-1 r does not change A^T lam."""
    eps = 1e-10 * jnp.trace(S) / 6 + 1e-12
    return jnp.linalg.inv(S + eps * jnp.eye(6, dtype=S.dtype))


def project_cone(x, normal, mu, mask):
    """Project forces (N,3) onto the Coulomb cones |x_t| <= mu x_n, x_n >= 0 (masked -> 0)."""
    a = jnp.sum(x * normal, -1)
    t = x - a[:, None] * normal
    tn = jnp.sqrt(jnp.sum(t * t, -1) + jnp.finfo(x.dtype).tiny)
    inside = tn <= mu * a
    polar = mu * tn <= -a
    beta = (a + mu * tn) / (1.0 + mu * mu)
    edge = beta[:, None] * normal + (mu * beta / tn)[:, None] * t
    out = jnp.where(inside[:, None], x, jnp.where(polar[:, None], 0.0, edge))
    return out * mask[:, None]


# ---------------------------------------------------------------------------------------------
# ADMM steps (state w = (z, u) as a tuple of arrays; params theta as a dict)
# ---------------------------------------------------------------------------------------------

def _phase1_rho0(th, opt: SolverOptions):
    G = _gram(th["r"], th["mask"], lambda y: y)
    return opt.rho1 * jnp.maximum(jnp.trace(G) / 6, 1.0) / jnp.maximum(th["mask"].sum(), 1.0)


def _phase1_setup(th, rho, opt: SolverOptions) -> dict:
    """Constants of phase 1 for penalty rho: c and (c I + A A^T)^-1, added to the params."""
    G = _gram(th["r"], th["mask"], lambda y: y)
    c = 1e-9 + rho  # (almost) no regularization: it would bias the achievable wrench
    return {**th, "rho": rho, "c": c, "Ginv": jnp.linalg.inv(c * jnp.eye(6, dtype=G.dtype) + G)}


def _phase1_step(w, th, opt: SolverOptions):
    """One ADMM step of phase 1: min 1/2 |A x - b|^2 (+ 1e-9 |x|^2 / 2), x in the cones."""
    z, u = w
    r, mask, b, rho, c = th["r"], th["mask"], th["b"], th["rho"], th["c"]
    rhs = _At(b, r, mask) + rho * (z - u)
    # (c I + A^T A)^-1 = (I - A^T (c I + A A^T)^-1 A) / c  (Woodbury)
    x = (rhs - _At(th["Ginv"] @ _A(rhs, r, mask), r, mask)) / c
    xr = opt.alpha * x + (1 - opt.alpha) * z
    z_new = project_cone(xr + u, th["normal"], th["mu"], mask)
    return (z_new, u + xr - z_new), x


def _phase2_minv(th):
    """Apply (P + rho I)^-1 of the phase-2 objective to (g_x (N,3), g_s ())."""
    p, rho, eta = th["p"], th["rho"], th["eta"]
    c = 1.0 + eta + rho
    pp = jnp.sum(p * p)
    denom = pp + rho - pp / c

    def apply(gx, gs):
        s = (gs + jnp.sum(p * gx) / c) / denom
        return (gx + s * p) / c, s
    return apply


def _phase2_rho0(th, opt: SolverOptions):
    return jnp.asarray(opt.rho2, th["r"].dtype)


def _phase2_setup(th, rho, opt: SolverOptions) -> dict:
    """Constants of phase 2 for penalty rho: S^-1, S = A (P + rho I)^-1 A^T (Schur complement)."""
    th = {**th, "rho": rho, "eta": jnp.asarray(opt.eta, th["r"].dtype)}
    minv = _phase2_minv(th)
    S = _gram(th["r"], th["mask"], lambda y: minv(y, jnp.zeros((), y.dtype))[0])
    return {**th, "Sinv": _inv_psd(S)}


def _phase2_step(w, th, opt: SolverOptions):
    """One ADMM step of phase 2: closest to s * p^ with A x = b2, x in the cones, s >= 0."""
    (zx, zs), (ux, us) = w
    r, mask, b2, rho = th["r"], th["mask"], th["b2"], th["rho"]
    minv = _phase2_minv(th)
    y0x, y0s = minv(rho * (zx - ux), rho * (zs - us))
    lam = th["Sinv"] @ (_A(y0x, r, mask) - b2)
    cx, cs = minv(_At(lam, r, mask), jnp.zeros((), r.dtype))
    x, s = y0x - cx, y0s - cs
    a = opt.alpha
    xr, sr = a * x + (1 - a) * zx, a * s + (1 - a) * zs
    zx_new = project_cone(xr + ux, th["normal"], th["mu"], mask)
    zs_new = jnp.maximum(sr + us, 0.0)
    return ((zx_new, zs_new), (ux + xr - zx_new, us + sr - zs_new)), (x, s)


PHASE1 = (_phase1_rho0, _phase1_setup, _phase1_step)
PHASE2 = (_phase2_rho0, _phase2_setup, _phase2_step)
_CHECK_EVERY = 25  # ADMM steps between convergence checks and penalty updates


def _norm(tree):
    return jnp.sqrt(sum(jnp.sum(leaf * leaf) for leaf in jax.tree_util.tree_leaves(tree)))


def _diff(a, b):
    return _norm(jax.tree_util.tree_map(jnp.subtract, a, b))


def _tol(opt: SolverOptions, dtype) -> float:
    """The stopping tolerance, no finer than the dtype resolves."""
    return max(opt.tol, 30 * float(jnp.finfo(dtype).eps))


def _iterate(phase, w0, th, opt: SolverOptions):
    """ADMM to convergence (|x - z| and the change of z below tol) or max_iters, with the
    penalty rho re-balanced every `_CHECK_EVERY` steps (OSQP's rule: rho *= sqrt(primal /
    dual residual), the scaled dual rescaled with it). Returns (w, rho, converged)."""
    rho0, setup, step = phase
    tol = _tol(opt, th["r"].dtype)
    lo, hi = 1e-6, 1e6

    def cond(carry):
        _, _, k, err = carry
        return (k < opt.max_iters) & (err > tol)

    def body(carry):
        w, rho, k, _ = carry
        thf = setup(th, rho, opt)
        w = jax.lax.fori_loop(0, _CHECK_EVERY - 1, lambda i, ww: step(ww, thf, opt)[0], w)
        w_new, x = step(w, thf, opt)
        primal, change = _diff(x, w_new[0]), _diff(w_new[0], w[0])
        ratio = jnp.sqrt(primal / jnp.maximum(rho * change, jnp.finfo(primal.dtype).tiny))
        factor = jnp.where((ratio > 3) | (ratio < 1 / 3), jnp.clip(ratio, 0.1, 10.0), 1.0)
        rho_new = jnp.clip(rho * factor, lo, hi)
        z, u = w_new
        u = jax.tree_util.tree_map(lambda a: a * (rho / rho_new), u)
        return (z, u), rho_new, k + _CHECK_EVERY, jnp.maximum(primal, change)

    rho = jax.lax.stop_gradient(rho0(th, opt))
    w, rho, _, err = jax.lax.while_loop(cond, body, (w0, rho, jnp.zeros((), jnp.int32),
                                                     jnp.asarray(jnp.inf, th["r"].dtype)))
    return w, rho, err <= tol


# ---------------------------------------------------------------------------------------------
# Fixed point with implicit differentiation
# ---------------------------------------------------------------------------------------------

@partial(jax.custom_vjp, nondiff_argnums=(0, 3))
def _fixed_point(phase, w0, th, opt):
    w, rho, converged = _iterate(phase, w0, th, opt)
    return w, jax.lax.stop_gradient(rho), converged


def _fixed_point_fwd(phase, w0, th, opt):
    out = _fixed_point(phase, w0, th, opt)
    return out, (out[0], out[1], th)


def _fixed_point_bwd(phase, opt, res, cot):
    """Adjoint of the fixed point w = T(w, th): v = w_bar + (dT/dw)^T v, th_bar = (dT/dth)^T v."""
    _, setup, step = phase
    w, rho, th = res
    w_bar = cot[0]
    _, vjp_w = jax.vjp(lambda ww: step(ww, setup(th, rho, opt), opt)[0], w)
    tol = _tol(opt, th["r"].dtype)

    def cond(carry):
        _, k, err = carry
        return (k < opt.max_iters) & (err > tol * (1.0 + _norm(w_bar)))

    def body(carry):
        v, k, _ = carry
        v_new = jax.tree_util.tree_map(jnp.add, w_bar, vjp_w(v)[0])
        return v_new, k + 1, _diff(v_new, v)

    dtype = jax.tree_util.tree_leaves(w)[0].dtype
    v, _, _ = jax.lax.while_loop(cond, body, (w_bar, jnp.zeros((), jnp.int32),
                                              jnp.asarray(jnp.inf, dtype)))
    _, vjp_th = jax.vjp(lambda t: step(w, setup(t, rho, opt), opt)[0], th)
    return jax.tree_util.tree_map(jnp.zeros_like, w), vjp_th(v)[0]


_fixed_point.defvjp(_fixed_point_fwd, _fixed_point_bwd)


# ---------------------------------------------------------------------------------------------
# One frame and the batch
# ---------------------------------------------------------------------------------------------

def _solve_frame(points, normals, penalty, mask, wrench, mu, opt: SolverOptions):
    """Solve one frame in physical units; see `solve` (no batch axis)."""
    dtype = points.dtype
    mask = mask.astype(dtype)
    n = jnp.maximum(mask.sum(), 1.0)
    L = jnp.sqrt(jnp.sum(jnp.sum(points * points, -1) * mask) / n)
    L = jnp.maximum(jax.lax.stop_gradient(L), 1e-3)
    F, tau = wrench[:3], wrench[3:]
    Fs = jax.lax.stop_gradient(jnp.maximum(jnp.linalg.norm(F) + jnp.linalg.norm(tau) / L, 1e-9))
    r = points / L
    b = jnp.concatenate([F, tau / L]) / Fs
    ptot = jnp.sum(jnp.linalg.norm(penalty, axis=-1) * mask)
    p = penalty * mask[:, None] / jnp.maximum(ptot, jnp.finfo(dtype).tiny)
    mu = jnp.broadcast_to(jnp.asarray(mu, dtype), mask.shape)
    th = {"r": r, "mask": mask, "normal": normals, "mu": mu, "b": b}
    zero = jnp.zeros_like(points)
    (z1, _), _, conv1 = _fixed_point(PHASE1, (zero, zero), th, opt)
    res1 = b - _A(z1, r, mask)
    feasible1 = _norm(res1) <= opt.feasible_tol * _norm(b)
    # Phase 2 only where the required wrench is reachable: on an unbalanced frame the reachable
    # target lies on the boundary of what the contacts can exert, where phase 2 is degenerate
    # (no interior point) and crawls; such a frame keeps phase 1's forces (an empty phase-2
    # problem converges at once and does not hold up the batch).
    mask2 = mask * feasible1
    th2 = {**th, "mask": mask2, "b2": jnp.where(feasible1, b, 0.0), "p": p * feasible1}
    s0 = jnp.zeros((), dtype)
    ((zx, zs), _), _, conv2 = _fixed_point(PHASE2, ((zero, s0), (zero, s0)), th2, opt)
    zx = jnp.where(feasible1, zx, z1)
    zs = jnp.where(feasible1, zs, 0.0)
    forces = zx * Fs
    achieved = jnp.concatenate([jnp.sum(forces * mask[:, None], 0),
                                jnp.sum(jnp.cross(points, forces) * mask[:, None], 0)])
    residual = wrench - achieved
    rel = jnp.sqrt(jnp.sum(residual[:3] ** 2) + jnp.sum((residual[3:] / L) ** 2)) / Fs
    scale = zs * Fs / jnp.maximum(ptot, jnp.finfo(dtype).tiny)
    return {"forces": forces, "scale": jnp.where(ptot > 0, scale, 0.0), "residual": residual,
            "relative_residual": rel, "phase1_feasible": feasible1, "converged": conv1 & conv2,
            "feasible": (rel <= opt.feasible_tol) & (mask.sum() > 0)}


def solve(points, normals, penalty, mask, wrench, mu=0.5, options: SolverOptions = SolverOptions()):
    """Balance a batch of frames (jit-able, vmapped, differentiable in every float input).

    Args:
      points: (B,N,3) contact points relative to the centre of mass, m.
      normals: (B,N,3) unit normals INTO the object (the direction of a pushing force).
      penalty: (B,N,3) penalty forces on the object, N (zero rows: no preferred force, e.g.
        support contacts).
      mask: (B,N) bool, real contacts (False: padding).
      wrench: (B,6) required wrench (F, tau) about the centre of mass, N and N m.
      mu: friction coefficient, scalar or (B,N).
      options: solver settings (static).

    Returns:
      dict of `forces` (B,N,3) on the object (N), `scale` (B,) with forces ~ scale * penalty,
      `residual` (B,6) required minus achieved wrench, `relative_residual` (B,),
      `phase1_feasible` (B,) bool (the required wrench is reachable), `converged` (B,) bool
      (both phases met `options.tol`) and `feasible` (B,) bool (balanced to
      `options.feasible_tol`, at least one contact).
    """
    mu = jnp.broadcast_to(jnp.asarray(mu, jnp.result_type(points)), jnp.shape(mask))
    return solve_jit(jnp.asarray(points), jnp.asarray(normals), jnp.asarray(penalty),
                      jnp.asarray(mask), jnp.asarray(wrench), mu, options)


@partial(jax.jit, static_argnums=(6,))
def solve_jit(points, normals, penalty, mask, wrench, mu, options):
    """The jitted batch behind `solve` (array arguments only, `mu` (B,N); `.lower` compiles it
    ahead of time, as `bench.balance` does)."""
    return jax.vmap(lambda *a: _solve_frame(*a, options))(points, normals, penalty, mask,
                                                          wrench, mu)


def split_normal_tangent(forces: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normal (signed, along `normals`) and tangential magnitudes of forces (..., 3)."""
    fn = np.sum(forces * normals, -1)
    ft = np.linalg.norm(forces - fn[..., None] * normals, axis=-1)
    return fn, ft
