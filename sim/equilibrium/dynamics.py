"""Object dynamics from a sequence: mass properties, smoothed motion, and the required wrench.

Model (docs/EQUILIBRIUM.md): the object is a rigid body, or two rigid parts joined by the hinge
of `egophi.sim.objects.load`, of known total mass (`object.json` `mass`) spread at uniform density
over the solid its mesh encloses. Each part's centre of mass and inertia come from exact
polyhedral integration (signed tetrahedra) of its closed mesh; a part whose mesh is open (ARCTIC
templates need not be closed) uses its convex hull instead, which over-estimates the volume of
concave parts but keeps the inertia positive definite (reported in `Inertia.closed`).

Motion: positions and rotation matrices of every part, taken to an inertial frame by the
sequence's `seq2inertial` (identity if absent), are smoothed and differentiated with a
Savitzky–Golay filter: at each frame a polynomial of degree `order` is fitted by least squares
to the valid frames of a `window`-frame window (the window is shifted inwards at the sequence
ends, as `scipy.signal.savgol_filter(mode="interp")` does, and invalid frames get weight zero).
Rotations are smoothed in log coordinates about each frame: for frame t the window's rotations
become rotation vectors `phi_j = log(R_j R_t^T)` (world frame, `phi_t = 0`), and the filter's
first and second derivatives of `phi` at t are the angular velocity and acceleration (exact, up
to the polynomial fit, since `w = J(phi)^-1 dphi` with `J = I + O(phi)`); a fixed-axis rotation
whose angle is a polynomial of degree <= order is differentiated exactly. The rotation within
one window must stay below pi.

Required wrench (what the contacts must exert on the object), about the whole object's centre
of mass `c`, for parts p of mass m_p, centre c_p, inertia I_p (world), angular velocity w_p:

    F   = sum_p m_p (a_p - g)                       (= m (a - g) for a rigid object)
    tau = sum_p (c_p - c) x m_p (a_p - g) + I_p alpha_p + w_p x I_p w_p

It is returned in the SEQUENCE frame (where the labels' contact points live). Hinge forces are
internal: the balance is of the whole object, not of each part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egophi.sim.core.errors import InputError

DEFAULT_WINDOW = 9
DEFAULT_ORDER = 3


@dataclass(frozen=True)
class Inertia:
    """Mass properties of an object's parts in the template frame.

    Attributes:
      mass: (P,) kg.
      com: (P,3) centres of mass, m, template frame.
      inertia: (P,3,3) inertia tensors about each part's centre of mass, kg m^2.
      closed: (P,) bool, False where the convex hull stood in for an open mesh.
    """

    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    closed: np.ndarray

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())


def _is_closed(faces: np.ndarray) -> bool:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(len(faces)) and bool(np.all(counts == 2))


def solid_moments(verts: np.ndarray, faces: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume, first moment (3,) and second moment (3,3) `int x x^T dV` of a closed mesh.

    Exact for a closed, consistently wound polyhedron (inward winding flips every sign, which is
    undone so the volume is positive).
    """
    a, b, c = (verts[faces[:, k]] for k in range(3))
    d = np.einsum("ij,ij->i", a, np.cross(b, c))  # 6 x signed tetrahedron volume
    s = a + b + c
    vol = d.sum() / 6
    first = (d[:, None] * s).sum(0) / 24
    second = np.einsum("t,tij->ij", d, np.einsum("ti,tj->tij", a, a) + np.einsum("ti,tj->tij", b, b)
                       + np.einsum("ti,tj->tij", c, c) + np.einsum("ti,tj->tij", s, s)) / 120
    sign = 1.0 if vol >= 0 else -1.0
    return sign * vol, sign * first, sign * second


def _part_moments(verts, faces, source) -> tuple[float, np.ndarray, np.ndarray, bool]:
    closed = _is_closed(faces)
    if not closed:
        from scipy.spatial import ConvexHull

        hull = ConvexHull(verts[np.unique(faces)])
        verts, faces = hull.points, hull.simplices
        centre = verts.mean(0)  # orient the hull's triangles outwards
        tri = verts[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.einsum("ij,ij->i", n, tri[:, 0] - centre) < 0
        faces = np.where(flip[:, None], faces[:, ::-1], faces)
    vol, first, second = solid_moments(verts, faces)
    if not vol > 1e-12:
        raise InputError(f"a part encloses no volume ({vol:.3g} m^3): no inertia", source)
    return vol, first, second, closed


def object_inertia(obj) -> Inertia:
    """Mass properties of every part of an `ArticulatedObject` (uniform density, total mass
    `obj.mass`).

    Raises:
      InputError: a part that encloses no volume.
    """
    moments = [_part_moments(*obj.part_mesh(p)[:2], obj.source) for p in range(obj.num_parts)]
    vols = np.array([m[0] for m in moments])
    density = obj.mass / vols.sum()
    mass, com, inertia = [], [], []
    for vol, first, second, _ in moments:
        c = first / vol
        C = density * (second - vol * np.outer(c, c))  # second moment about the part's COM
        mass.append(density * vol)
        com.append(c)
        inertia.append(np.trace(C) * np.eye(3) - C)
    return Inertia(np.array(mass), np.array(com), np.array(inertia),
                   np.array([m[3] for m in moments]))


# ---------------------------------------------------------------------------------------------
# Savitzky–Golay with invalid frames
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SavGol:
    """Per-frame Savitzky–Golay weights: derivative d at frame t is sum_k w[d, t, k] x[idx[t, k]].

    Attributes:
      idx: (F,W) window frame indices.
      weights: (3,F,W) weights of the value, first and second derivative (per second).
      ok: (F,) bool, the frame is valid and its window holds at least order + 1 valid frames.
    """

    idx: np.ndarray
    weights: np.ndarray
    ok: np.ndarray

    def apply(self, x, xp=np):
        """(value, first, second derivative) of x (F, ...) along the frame axis."""
        g = xp.asarray(x)[self.idx]  # (F,W,...)
        w = xp.asarray(self.weights, dtype=g.dtype)
        return tuple(xp.einsum("fw,fw...->f...", w[d], g) for d in range(3))


def savgol(num_frames: int, fps: float, window: int = DEFAULT_WINDOW, order: int = DEFAULT_ORDER,
           valid: np.ndarray | None = None) -> SavGol:
    """Savitzky–Golay value/velocity/acceleration weights for `num_frames` frames at `fps`.

    Args:
      num_frames: F.
      fps: frame rate, Hz.
      window: frames per fit (odd, >= 3; capped at F).
      order: polynomial degree (>= 2; capped at window - 1).
      valid: (F,) bool, frames whose pose may be used (default all).

    Raises:
      InputError: a bad window, order or frame rate.
    """
    if not fps > 0 or not np.isfinite(fps):
        raise InputError(f"--fps must be a positive frame rate, got {fps}")
    if window < 3 or window % 2 == 0:
        raise InputError(f"--sg-window must be an odd number >= 3, got {window}")
    if order < 2 or order >= window:
        raise InputError(f"--sg-order must be in 2..window-1 = {window - 1}, got {order}")
    F = int(num_frames)
    valid = np.ones(F, bool) if valid is None else np.asarray(valid, bool).reshape(F)
    W = min(window, F)
    deg = min(order, W - 1)
    lo = np.clip(np.arange(F) - W // 2, 0, max(F - W, 0))
    idx = lo[:, None] + np.arange(W)[None]
    dt = (idx - np.arange(F)[:, None]).astype(np.float64)  # frames relative to t
    wv = valid[idx].astype(np.float64)
    X = dt[..., None] ** np.arange(deg + 1)  # (F,W,deg+1)
    XtW = np.swapaxes(X, 1, 2) * wv[:, None, :]
    count = wv.sum(1)
    ok = valid & (count >= deg + 1) & (deg >= 2)
    gram = XtW @ X + np.where(ok, 0.0, 1.0)[:, None, None] * np.eye(deg + 1)
    coef = np.linalg.solve(gram, XtW)  # (F,deg+1,W)
    weights = np.zeros((3, F, W))
    for d, factor in enumerate((1.0, fps, 2.0 * fps * fps)):
        if d <= deg:
            weights[d] = factor * coef[:, d]
    weights[:, ~ok] = 0.0
    return SavGol(idx, weights, ok)


# ---------------------------------------------------------------------------------------------
# Required wrench
# ---------------------------------------------------------------------------------------------

def _vee_asym(M, xp):
    """vee(0.5 (M - M^T)) for (..., 3, 3)."""
    return 0.5 * xp.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                           M[..., 1, 0] - M[..., 0, 1]], axis=-1)


def log_so3(M, xp=np):
    """Rotation vectors of rotation matrices (..., 3, 3), smooth (and differentiable) at the
    identity; angles must stay below pi."""
    s = _vee_asym(M, xp)  # sin(theta) * axis
    c = 0.5 * (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0)
    ss = xp.sum(s * s, -1)
    small = ss < 1e-12
    sn = xp.sqrt(xp.where(small, 1.0, ss))
    theta = xp.arctan2(sn, c)
    factor = xp.where(small, 1.0 + ss / 6.0, theta / sn)  # theta / sin(theta)
    return factor[..., None] * s


def _angular_rates(R, sg: SavGol, xp):
    """(omega, alpha) (F,P,3) from rotations R (F,P,3,3) by SG in log coordinates per frame."""
    rel = xp.einsum("fwpij,fpkj->fwpik", R[sg.idx], R)  # R_j R_t^T over each window
    centre = (np.asarray(sg.idx) == np.arange(len(sg.idx))[:, None])[:, :, None, None]
    phi = xp.where(centre, 0.0, log_so3(rel, xp))  # exactly zero at j = t (no NaN gradients)
    w = xp.asarray(sg.weights, dtype=R.dtype)
    return (xp.einsum("fw,fwpi->fpi", w[1], phi), xp.einsum("fw,fwpi->fpi", w[2], phi))


def wrench_from_transforms(part_tf, inertia: Inertia, sg: SavGol, gravity, seq2inertial=None,
                           xp=np) -> dict:
    """Required wrench about the centre of mass, in the sequence frame (numpy or JAX).

    Args:
      part_tf: (F,P,4,4) world <- template transform of each part, sequence frame.
      inertia: the parts' mass properties.
      sg: filter weights (`savgol`).
      gravity: (3,) m/s^2 in the inertial frame.
      seq2inertial: (F,4,4) sequence -> inertial rigid transforms, or None (identity).
      xp: `numpy` or `jax.numpy` (the JAX path is differentiable in `part_tf`).

    Returns:
      dict of `wrench` (F,6) = (F, tau) in N and N m and `com` (F,3) m, both in the sequence
      frame, and, in the inertial frame, `acc` (F,3) of the centre of mass, `omega` and `alpha`
      (F,3) of part 0.
    """
    tf = xp.asarray(part_tf)
    if seq2inertial is not None:
        S = xp.asarray(seq2inertial, dtype=tf.dtype)
        tf = xp.einsum("fij,fpjk->fpik", S, tf)
    R, t = tf[..., :3, :3], tf[..., :3, 3]
    m = xp.asarray(inertia.mass, dtype=tf.dtype)
    com_p = xp.einsum("fpij,pj->fpi", R, xp.asarray(inertia.com, dtype=tf.dtype)) + t
    _, _, acc_p = sg.apply(com_p, xp)
    omega, alpha = _angular_rates(R, sg, xp)
    Rt = xp.swapaxes(R, -1, -2)
    I_w = R @ xp.asarray(inertia.inertia, dtype=tf.dtype)[None] @ Rt
    g = xp.asarray(gravity, dtype=tf.dtype)
    lin = m[None, :, None] * (acc_p - g)  # (F,P,3)
    com = xp.einsum("p,fpi->fi", m, com_p) / m.sum()
    Iw = xp.einsum("fpij,fpj->fpi", I_w, omega)
    tau = (xp.cross(com_p - com[:, None], lin) + xp.einsum("fpij,fpj->fpi", I_w, alpha)
           + xp.cross(omega, Iw)).sum(1)
    force = lin.sum(1)
    if seq2inertial is not None:
        RS, tS = S[:, :3, :3], S[:, :3, 3]
        force = xp.einsum("fji,fj->fi", RS, force)
        tau = xp.einsum("fji,fj->fi", RS, tau)
        com_seq = xp.einsum("fji,fj->fi", RS, com - tS)
    else:
        com_seq = com
    acc = xp.einsum("p,fpi->fi", m, acc_p) / m.sum()
    return {"wrench": xp.concatenate([force, tau], axis=-1), "com": com_seq, "acc": acc,
            "omega": omega[:, 0], "alpha": alpha[:, 0]}


def part_transforms_jax(obj, arti, rot, trans):
    """JAX twin of `ArticulatedObject.part_transforms` (differentiable in the pose)."""
    import jax.numpy as jnp

    from egophi.sim.core.rotation import axis_angle_to_matrix_jax

    F = rot.shape[0]
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], rot.dtype), (F, 1, 4))
    base = jnp.concatenate([jnp.concatenate([axis_angle_to_matrix_jax(rot), trans[:, :, None]], 2),
                            bottom], 1)
    if obj.num_parts == 1:
        return base[:, None]
    axis, pivot = jnp.asarray(obj.axis, rot.dtype), jnp.asarray(obj.pivot, rot.dtype)
    ra = axis_angle_to_matrix_jax(axis[None] * arti[:, None])
    art = jnp.concatenate([jnp.concatenate([ra, (pivot - ra @ pivot)[:, :, None]], 2), bottom], 1)
    return jnp.stack([base, base @ art], axis=1)


@dataclass(frozen=True)
class Dynamics:
    """Required wrench of every frame of a sequence.

    Attributes:
      wrench: (F,6) (F, tau) about the centre of mass, sequence frame, N and N m.
      com: (F,3) centre of mass, sequence frame, m.
      valid: (F,) bool, frames whose motion could be estimated.
      acc: (F,3) acceleration of the centre of mass, inertial frame, m/s^2.
      omega: (F,3) angular velocity of the base part, inertial frame, rad/s.
      inertia: the parts' mass properties.
      gravity: (3,) m/s^2, inertial frame.
      fps, window, order: the filter used.
    """

    wrench: np.ndarray
    com: np.ndarray
    valid: np.ndarray
    acc: np.ndarray
    omega: np.ndarray
    inertia: Inertia
    gravity: np.ndarray
    fps: float
    window: int
    order: int


def sequence_dynamics(seq, obj, fps: float, gravity, window: int = DEFAULT_WINDOW,
                      order: int = DEFAULT_ORDER) -> Dynamics:
    """The required wrench of every frame of `seq` (float64 numpy).

    Args:
      seq: `Sequence` (object poses; optional `object_valid` and `seq2inertial`).
      obj: its `ArticulatedObject`.
      fps: frame rate, Hz.
      gravity: (3,) m/s^2 in the inertial frame.
      window, order: Savitzky–Golay window (frames) and degree.
    """
    inertia = object_inertia(obj)
    valid = getattr(seq, "object_valid", None)
    sg = savgol(seq.num_frames, fps, window, order, valid)
    tf = obj.part_transforms(seq.object_arti, seq.object_rot, seq.object_trans)
    out = wrench_from_transforms(tf, inertia, sg, np.asarray(gravity, np.float64),
                                 getattr(seq, "seq2inertial", None))
    wrench = np.where(sg.ok[:, None], out["wrench"], np.nan)
    return Dynamics(wrench, out["com"], sg.ok, out["acc"], out["omega"], inertia,
                    np.asarray(gravity, np.float64), float(fps), int(window), int(order))
