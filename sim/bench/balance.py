"""Benchmark of the equilibrium solver: frames/s, residuals, error against the float64 reference,
and the penalty-to-equilibrium force ratio of balanced datasets.

`grasp_frames` draws realistic frames procedurally: an object of 0.1–1.1 kg held by 1–5 contact
patches of 4–24 vertices on the faces of a 6–16 cm box, penalty forces of 87.5–120 N along the
face normals (the label law's range), and a required wrench `F = m (a - g)`, `tau = I alpha`
with |a| <= 3 m/s^2 and |alpha| <= 10 rad/s^2. About a tenth of the frames cannot be balanced
(one-sided patches), as in real data.
"""

from __future__ import annotations

import time

import numpy as np

from egophi.sim.formats.label_schema import EQ_FEASIBLE, EQ_WRENCH, key_of
from egophi.sim.formats.sequence import SIDES

G = 9.81


def grasp_frames(rng: np.random.Generator, frames: int, max_contacts: int = 64) -> dict[str, np.ndarray]:
    """(B,N,3) points / normals / penalty, (B,N) mask and (B,6) wrench of random grasps."""
    N = max_contacts
    out = {"points": np.zeros((frames, N, 3)), "normals": np.tile([0.0, 0.0, 1.0], (frames, N, 1)),
           "penalty": np.zeros((frames, N, 3)), "mask": np.zeros((frames, N), bool),
           "wrench": np.zeros((frames, 6))}
    for b in range(frames):
        half = rng.uniform(0.03, 0.08, 3)
        mass = rng.uniform(0.1, 1.1)
        patches = int(rng.integers(1, 6))
        faces = rng.choice(6, size=patches, replace=patches > 6)
        k = 0
        for face in faces:
            axis, sign = face % 3, (1.0 if face < 3 else -1.0)
            n_pts = int(min(rng.integers(4, 25), N - k))
            if n_pts <= 0:
                break
            p = rng.uniform(-0.8, 0.8, (n_pts, 3)) * half
            p[:, axis] = sign * half[axis]
            normal = np.zeros(3)
            normal[axis] = -sign  # into the object
            sl = slice(k, k + n_pts)
            out["points"][b, sl], out["normals"][b, sl] = p, normal
            out["penalty"][b, sl] = rng.uniform(87.5, 120.0, (n_pts, 1)) * normal
            out["mask"][b, sl] = True
            k += n_pts
        a = rng.normal(size=3)
        a *= rng.uniform(0, 3.0) / max(np.linalg.norm(a), 1e-9)
        alpha = rng.normal(size=3)
        alpha *= rng.uniform(0, 10.0) / max(np.linalg.norm(alpha), 1e-9)
        inertia = mass / 3 * np.array([half[1] ** 2 + half[2] ** 2, half[0] ** 2 + half[2] ** 2,
                                       half[0] ** 2 + half[1] ** 2])
        out["wrench"][b] = np.concatenate([mass * (a + [0, 0, G]), inertia * alpha])
    return out


def _percentiles(x: np.ndarray) -> dict[str, float]:
    if not len(x):
        return {}
    return {f"p{q}": float(np.percentile(x, q)) for q in (50, 90, 99)} | {"max": float(x.max())}


def bench_solver(batch: int = 4096, max_contacts: int = 64, repeat: int = 3, reference: int = 32,
                 seed: int = 0, progress: bool = True, max_iters: int = 4000) -> dict:
    """Time `equilibrium.solve` on the default JAX device and compare with the reference.

    Args:
      batch: frames per call (>= 4096 for the reported figure).
      max_contacts: contacts per frame (padded).
      repeat: timed calls (after an ahead-of-time compile); the best is reported.
      reference: frames also solved by the cvxpy/Clarabel reference (0: skip).
      seed: frame generator seed.
      progress: print what runs.
      max_iters: ADMM iteration cap per phase.

    Returns:
      JSON-ready dict: device, dtype, frames/s, feasible fraction, residual percentiles,
      reference errors.
    """
    import jax
    import jax.numpy as jnp

    from egophi.sim.bench.metrics import device_call_seconds
    from egophi.sim.equilibrium.solver import SolverOptions, solve_jit

    data = grasp_frames(np.random.default_rng(seed), batch, max_contacts)
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    args = [jnp.asarray(data[k], dtype if data[k].dtype != bool else bool)
            for k in ("points", "normals", "penalty", "mask", "wrench")]
    opt = SolverOptions(max_iters=max_iters)
    args.append(jnp.full(data["mask"].shape, 0.5, dtype))
    t0 = time.perf_counter()
    compiled = solve_jit.lower(*args, opt).compile()  # compile without running
    compile_s = time.perf_counter() - t0
    times, out = device_call_seconds(lambda: compiled(*args), repeat)
    out = {k: np.asarray(v) for k, v in out.items()}
    feasible = out["feasible"]
    result_conv = float(out["converged"].mean())
    result = {"device": str(jax.devices()[0]), "dtype": np.dtype(dtype).name, "batch": batch,
              "max_contacts": max_contacts, "max_iters": max_iters,
              "converged_fraction": result_conv, "compile_s": round(compile_s, 2),
              "seconds": round(min(times), 4), "frames_per_s": round(batch / min(times), 1),
              "feasible_fraction": float(feasible.mean()),
              "relative_residual_feasible": _percentiles(out["relative_residual"][feasible]),
              "relative_residual_infeasible": _percentiles(out["relative_residual"][~feasible])}
    if progress:
        print(f"{result['device']} {result['dtype']}: {result['frames_per_s']} frames/s at batch "
              f"{batch} (compile {compile_s:.1f} s)", flush=True)
    if reference > 0:
        result["reference"] = compare_reference(data, out, reference)
    return result


def compare_reference(data: dict, out: dict, frames: int) -> dict:
    """Max force and residual errors (relative to the frame's required |F|; forces split into
    balanced and unbalanced frames, whose least-squares forces are not unique) and feasible-flag
    agreement of the first `frames` frames against `equilibrium.reference.solve_frame_reference`."""
    from egophi.sim.equilibrium.reference import solve_frame_reference

    errors, feas, res_err, agree, seconds = [], [], [], 0, 0.0
    for b in range(min(frames, len(data["mask"]))):
        m = data["mask"][b]
        t0 = time.perf_counter()
        ref = solve_frame_reference(data["points"][b, m], data["normals"][b, m],
                                    data["penalty"][b, m], data["wrench"][b], 0.5)
        seconds += time.perf_counter() - t0
        scale = max(np.linalg.norm(data["wrench"][b, :3]), 1e-9)
        errors.append(np.abs(out["forces"][b, m] - ref["forces"]).max() / scale)
        res_err.append(np.abs(out["residual"][b] - ref["residual"]).max() / scale)
        feas.append(ref["feasible"])
        agree += int(ref["feasible"] == bool(out["feasible"][b]))
    errors, feas = np.asarray(errors), np.asarray(feas, bool)
    return {"frames": len(errors), "force_error_rel_balanced": _percentiles(errors[feas]),
            "force_error_rel_unbalanced": _percentiles(errors[~feas]),
            "residual_error_rel": _percentiles(np.asarray(res_err)),
            "feasible_agreement": agree / max(len(errors), 1),
            "reference_frames_per_s": round(len(errors) / max(seconds, 1e-9), 2)}


def force_ratio(labels_list) -> dict:
    """Penalty vs equilibrium totals over balanced label files (frames with hand contact).

    Per frame: `penalty` = sum_i |p_i| over in-contact hand vertices, `equilibrium` = sum_i
    |f_eq_i| over hand vertices, `support` = the same over support contacts, `required` =
    |F| = m |a - g|. Medians (N) over frames with hand contact, over balanced ones for the
    equilibrium totals, and over balanced frames off the support ("held": the hands carry the
    whole object).
    """
    rows = {k: [] for k in ("pen", "eq", "sup", "req", "ok")}
    for lab in labels_list:
        touch = sum(lab.hand(s)[1].any(1) for s in SIDES) > 0
        pen = sum(np.linalg.norm(lab.hand(s)[0], axis=-1) * lab.hand(s)[1] for s in SIDES)
        eq = sum(np.linalg.norm(lab.extra[key_of(s, "force", True)], axis=-1) for s in SIDES)
        sup = lab.extra.get(key_of("object", "force", True))  # the support force
        sup = np.zeros(len(touch)) if sup is None else np.linalg.norm(sup, axis=-1).sum(1)
        rows["pen"].append(pen.sum(1)[touch])
        rows["eq"].append(eq.sum(1)[touch])
        rows["sup"].append(sup[touch])
        rows["req"].append(np.linalg.norm(lab.extra[EQ_WRENCH][touch, :3], axis=-1))
        rows["ok"].append(lab.extra[EQ_FEASIBLE][touch])
    pen, eq, sup, req, ok = (np.concatenate(rows[k]) if rows[k] else np.zeros(0)
                             for k in ("pen", "eq", "sup", "req", "ok"))
    held = ok & (sup == 0)

    def med(x):
        return float(np.nanmedian(x)) if len(x) else float("nan")
    return {"frames_with_contact": int(len(pen)), "balanced_fraction": float(ok.mean()) if len(ok) else 0.0,
            "held_frames": int(held.sum()), "penalty_total_N": med(pen), "required_N": med(req),
            "equilibrium_hands_N": med(eq[ok]), "equilibrium_support_N": med(sup[ok]),
            "held_penalty_total_N": med(pen[held]), "held_equilibrium_hands_N": med(eq[held]),
            "held_required_N": med(req[held]),
            "ratio_penalty_to_equilibrium": med(pen[ok] / np.maximum(eq[ok], 1e-12)),
            "held_ratio_penalty_to_equilibrium": med(pen[held] / np.maximum(eq[held], 1e-12)),
            "ratio_penalty_to_required": med(pen / np.maximum(req, 1e-12))}
