"""Equilibrium labels: contact forces that balance the object's recorded motion.

`balance_labels` takes a sequence, its (penalty) labels and the object, computes the required
wrench of every frame (`egophi.sim.equilibrium.dynamics`), gathers the contacts (the in-contact vertices of
both hands, plus object vertices within `support_tol` of an optional support plane) and solves
the friction-cone QP of `egophi.sim.equilibrium.solver` in batches. It returns the labels with the
schema-2 equilibrium arrays added (`egophi.sim.label.compute.EQ_VERTEX_GROUPS`, `EQ_FRAME_KEYS`):

* `left_force_eq`, `right_force_eq` (F,V,3) N: force on each hand vertex (the same convention as
  `*_force`: what the object exerts on the hand; the hand exerts the opposite on the object),
  with `*_force_eq_normal` / `*_force_eq_tangent` (F,V) magnitudes;
* `support_force_eq` (F,V_O,3) N: force of the support plane on object vertices (if used);
* `eq_wrench` (F,6) required wrench, `eq_residual` (F,6) required minus achieved, `eq_com`
  (F,3), `eq_scale` (F,) (forces ~ scale x penalty), `eq_feasible` (F,), `eq_status` (F,):
  see `STATUS`. No frame is dropped: unbalanced frames keep their best forces and their residual.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.equilibrium.dynamics import DEFAULT_ORDER, DEFAULT_WINDOW, sequence_dynamics
from egophi.sim.formats import label_schema as ls
from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.sequence import SIDES

log = logging.getLogger("egophi.sim.equilibrium.balance")
# eq_status codes
STATUS = {0: "balanced", 1: "no contact", 2: "cannot balance (friction cone or contact geometry)",
          3: "no motion estimate (object pose invalid in the filter window)",
          4: "solver did not converge"}
_KIND_SUPPORT = 2


@dataclass(frozen=True)
class BalanceConfig:
    """Settings of the equilibrium labels.

    Attributes:
      mu: Coulomb friction coefficient of every contact.
      fps: frame rate, Hz (None: the sequence's `fps`).
      gravity: (3,) m/s^2 in the inertial frame (None: the sequence's `gravity`).
      window, order: Savitzky–Golay window (frames) and degree.
      support_plane: (4,) plane (n, d), n.x + d = 0, unit n towards the object, sequence frame
        (None: the sequence's `support_plane`, if any; `False`-like empty tuple: none).
      support_tol: object vertices closer than this to the plane touch it, m.
      batch: frames per solver call.
    """

    mu: float = 0.5
    fps: float | None = None
    gravity: tuple[float, float, float] | None = None
    window: int = DEFAULT_WINDOW
    order: int = DEFAULT_ORDER
    support_plane: tuple[float, ...] | None = None
    support_tol: float = 0.0025
    batch: int = 4096


@dataclass(frozen=True)
class Contacts:
    """Padded contacts of every frame (sequence frame).

    Attributes:
      points: (F,N,3) m; normals: (F,N,3) unit, into the object; penalty: (F,N,3) N on the
      object; mask: (F,N) bool; kind: (F,N) int8 0 left, 1 right, 2 support; vert: (F,N) int64.
    """

    points: np.ndarray
    normals: np.ndarray
    penalty: np.ndarray
    mask: np.ndarray
    kind: np.ndarray
    vert: np.ndarray


def gather_contacts(seq, labels, obj_verts: np.ndarray | None = None, support_plane=None,
                    support_tol: float = 0.0025) -> tuple[Contacts, int]:
    """Contacts of every frame: in-contact hand vertices and, optionally, support vertices.

    A hand contact acts at the hand vertex, along the reaction of its penalty force (the object
    normal); in-contact vertices without a penalty force have no normal and are skipped.

    Args:
      seq: the sequence.
      labels: its `Labels`.
      obj_verts: (F,V_O,3) posed object vertices (needed with a support plane).
      support_plane: (4,) or None.
      support_tol: m.

    Returns:
      (Contacts, number of skipped contacts without a normal).
    """
    F = labels.num_frames
    per_frame: list[list[tuple]] = [[] for _ in range(F)]
    skipped = 0
    for k, side in enumerate(SIDES):
        force, contact, _ = labels.hand(side)
        verts = np.asarray(getattr(seq, f"{side}_verts"), np.float64)
        valid = np.asarray(getattr(seq, f"{side}_valid"), bool)
        mag = np.linalg.norm(force, axis=-1)
        use = contact & valid[:, None]
        skipped += int((use & (mag <= 0)).sum())
        f_idx, v_idx = np.nonzero(use & (mag > 0))
        pen = -np.asarray(force[f_idx, v_idx], np.float64)
        for f, v, p, x in zip(f_idx, v_idx, pen, verts[f_idx, v_idx]):
            per_frame[f].append((x, p / np.linalg.norm(p), p, k, v))
    if support_plane is not None:
        n, d = np.asarray(support_plane[:3], np.float64), float(support_plane[3])
        dist = obj_verts @ n + d
        for f, v in zip(*np.nonzero(dist < support_tol)):
            per_frame[f].append((obj_verts[f, v], n, np.zeros(3), _KIND_SUPPORT, v))
    N = max([len(c) for c in per_frame] + [1])
    out = {"points": np.zeros((F, N, 3)), "normals": np.tile([0.0, 0.0, 1.0], (F, N, 1)),
           "penalty": np.zeros((F, N, 3)), "mask": np.zeros((F, N), bool),
           "kind": np.zeros((F, N), np.int8), "vert": np.zeros((F, N), np.int64)}
    for f, items in enumerate(per_frame):
        if not items:
            continue
        n = len(items)
        out["points"][f, :n] = [c[0] for c in items]
        out["normals"][f, :n] = [c[1] for c in items]
        out["penalty"][f, :n] = [c[2] for c in items]
        out["mask"][f, :n] = True
        out["kind"][f, :n] = [c[3] for c in items]
        out["vert"][f, :n] = [c[4] for c in items]
    return Contacts(**out), skipped


def _pad(n: int, quantum: int = 32) -> int:
    return max(quantum, -(-n // quantum) * quantum)


def _fit(a: np.ndarray, rows: int, cols: int | None, fill) -> np.ndarray:
    """Pad (or cut) axis 0 to `rows` and axis 1 to `cols` (None: keep)."""
    if cols is not None:
        a = a[:, :cols]
    width = [(0, rows - a.shape[0])] + [(0, 0)] * (a.ndim - 1)
    if cols is not None:
        width[1] = (0, cols - a.shape[1])
    return np.pad(a, width, constant_values=fill)


def solve_contacts(contacts: Contacts, com: np.ndarray, wrench: np.ndarray, mu: float,
                   batch: int = 4096, options=None, progress: bool = False) -> dict[str, np.ndarray]:
    """Run the solver over all frames in batches (contact points made relative to `com`).

    Frames with a non-finite wrench are solved with a zero wrench and must be flagged by the
    caller. Returns the solver's dict as numpy arrays (forces on the object, (F,N,3)).
    """
    import jax.numpy as jnp
    from tqdm import tqdm

    from egophi.sim.equilibrium.solver import SolverOptions, solve

    options = options or SolverOptions()
    F, Nmax = contacts.mask.shape
    points = contacts.points - np.asarray(com)[:, None]
    w = np.nan_to_num(np.asarray(wrench, np.float64), nan=0.0)
    parts: list[dict] = []
    for s in tqdm(range(0, F, batch), disable=not progress, desc="balance", unit="batch"):
        sl = slice(s, min(s + batch, F))
        B = sl.stop - sl.start
        rows = batch if F > batch else B  # one shape per run: the last batch is padded
        N = _pad(int(contacts.mask[sl].sum(1).max()))
        out = solve(jnp.asarray(_fit(points[sl], rows, N, 0.0)),
                    jnp.asarray(_fit(contacts.normals[sl], rows, N, 1.0)),
                    jnp.asarray(_fit(contacts.penalty[sl], rows, N, 0.0)),
                    jnp.asarray(_fit(contacts.mask[sl], rows, N, False)),
                    jnp.asarray(_fit(w[sl], rows, None, 0.0)), mu, options)
        out = {k: np.asarray(v)[:B] for k, v in out.items()}
        out["forces"] = _fit(out["forces"], B, Nmax, 0.0)
        parts.append(out)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _scatter(contacts: Contacts, forces: np.ndarray, kind: int, shape: tuple) -> tuple:
    """Dense (F,V,3) forces on the object at `kind` contacts, and their normal / tangent."""
    dense = np.zeros((*shape, 3))
    fn = np.zeros(shape)
    ft = np.zeros(shape)
    sel = contacts.mask & (contacts.kind == kind)
    f_idx, n_idx = np.nonzero(sel)
    v_idx = contacts.vert[f_idx, n_idx]
    f = forces[f_idx, n_idx]
    n = contacts.normals[f_idx, n_idx]
    a = np.sum(f * n, -1)
    dense[f_idx, v_idx] = f
    fn[f_idx, v_idx] = a
    ft[f_idx, v_idx] = np.linalg.norm(f - a[:, None] * n, axis=-1)
    return dense, fn, ft


def _resolve(value, seq_value, name: str, flag: str, path):
    if value is not None:
        return value
    if seq_value is not None:
        return seq_value
    raise InputError(f"no {name}: the sequence has no '{name}' key; pass {flag}", path)


def balance_labels(seq, labels, obj, config: BalanceConfig = BalanceConfig(), options=None,
                   progress: bool = False):
    """Equilibrium labels of one sequence (see the module docstring).

    Args:
      seq: the `Sequence` the labels were computed for.
      labels: its `Labels` (schema 1 or 2).
      obj: the sequence's `ArticulatedObject` (mass from object.json).
      config: settings.
      options: `equilibrium.SolverOptions` (default settings if None).
      progress: tqdm bar over batches.

    Returns:
      `Labels` with the equilibrium arrays in `extra` and `meta["equilibrium"]`.

    Raises:
      InputError: no frame rate or gravity, mismatched labels, a bad support plane.
    """
    from egophi.sim.equilibrium.solver import SolverOptions

    path = getattr(seq, "path", None)
    if labels.num_frames != seq.num_frames:
        raise InputError(f"labels have {labels.num_frames} frames, the sequence {seq.num_frames}",
                         path)
    for side in SIDES:
        n_seq, n_lab = np.shape(getattr(seq, f"{side}_verts"))[1], labels.hand(side)[1].shape[1]
        if n_seq != n_lab:
            raise InputError(f"{side} hand: labels have {n_lab} vertices, the sequence {n_seq}", path)
    if labels.object_contact.shape[1] != obj.num_verts:
        raise InputError(f"labels have {labels.object_contact.shape[1]} object vertices, the "
                         f"object {obj.num_verts}", path)
    if not config.mu >= 0:
        raise InputError(f"--mu must be >= 0, got {config.mu}")
    fps = float(_resolve(config.fps, getattr(seq, "fps", None), "fps", "--fps", path))
    gravity = np.asarray(_resolve(config.gravity, getattr(seq, "gravity", None), "gravity",
                                  "--gravity GX GY GZ", path), np.float64)
    plane = config.support_plane if config.support_plane is not None else getattr(seq, "support_plane", None)
    if plane is not None and len(plane) == 0:
        plane = None
    if plane is not None:
        plane = np.asarray(plane, np.float64)
        norm = np.linalg.norm(plane[:3])
        if plane.shape != (4,) or not norm > 0:
            raise InputError(f"--support-plane needs NX NY NZ D with a non-zero normal, got {plane.tolist()}")
        plane = plane / norm
    options = options or SolverOptions()
    t0 = time.perf_counter()
    dyn = sequence_dynamics(seq, obj, fps, gravity, config.window, config.order)
    obj_verts = obj.pose(seq.object_arti, seq.object_rot, seq.object_trans) if plane is not None else None
    contacts, skipped = gather_contacts(seq, labels, obj_verts, plane, config.support_tol)
    sol = solve_contacts(contacts, dyn.com, dyn.wrench, config.mu, config.batch, options, progress)
    seconds = time.perf_counter() - t0

    has_contact = contacts.mask.any(1)
    status = np.where(sol["feasible"], 0, np.where(sol["phase1_feasible"], 4, 2)).astype(np.int8)
    status[~has_contact] = 1
    status[~dyn.valid] = 3
    forces = np.where((status == 3)[:, None, None], 0.0, sol["forces"])
    residual = np.where(dyn.valid[:, None], sol["residual"], np.nan)
    extra = {ls.EQ_WRENCH: dyn.wrench, ls.EQ_COM: dyn.com, ls.EQ_RESIDUAL: residual,
             ls.EQ_SCALE: np.where(dyn.valid, sol["scale"], np.nan), ls.EQ_FEASIBLE: status == 0,
             ls.EQ_STATUS: status}
    for k, side in enumerate(SIDES):
        shape = labels.hand(side)[1].shape
        f_obj, fn, ft = _scatter(contacts, forces, k, shape)
        extra.update({key_of(side, "force", True): -f_obj, key_of(side, "normal", True): fn,
                      key_of(side, "tangent", True): ft})
    if plane is not None:
        extra[key_of("object", "force", True)] = _scatter(contacts, forces, _KIND_SUPPORT,
                                             labels.object_contact.shape)[0]
    counts = {STATUS[c]: int((status == c).sum()) for c in STATUS}
    meta = {**labels.meta, "schema": _schema(), "equilibrium": {
        "mu": float(config.mu), "fps": fps, "gravity": gravity.tolist(),
        "savgol": {"window": int(config.window), "order": int(config.order)},
        "mass": float(obj.mass), "part_masses": dyn.inertia.mass.tolist(),
        "closed_parts": dyn.inertia.closed.tolist(),
        "support_plane": None if plane is None else plane.tolist(),
        "support_tol": float(config.support_tol), "solver": asdict(options),
        "status_codes": {str(k): v for k, v in STATUS.items()}, "status_counts": counts,
        "skipped_contacts_without_normal": skipped,
        "frame": "sequence frame; wrench about the centre of mass",
        "timing": {"seconds": round(seconds, 3),
                   "frames_per_s": round(labels.num_frames / max(seconds, 1e-9), 2)}}}
    if skipped:
        log.warning("%s: %d in-contact vertices without a penalty force (no normal) skipped",
                    path or "sequence", skipped)
    return labels.replace(meta=meta, extra={**labels.extra, **extra})


def _schema() -> str:
    from egophi.sim.formats.label_schema import SCHEMA

    return SCHEMA
