"""Touch and grasp poses by optimization against the object surface.

A hand (any `HandModel` in MANO's pose convention; `model_pose` removes the mean pose a model
adds unless `flat_hand_mean`) is driven by a small anatomical parametrization (`HandRig`): per
finger MCP flexion / abduction, PIP and DIP flexion, and five thumb DOFs, each a rotation about
an axis derived from the rest skeleton (flexion turns a bone toward the palm normal) within
joint limits. A `GraspPlan` names contact targets on the posed object surface (fingertip and
palm pads; points and outward normals) for one of the touch types of EgoPHI's real capture —
single-finger press, two-finger pinch, multi-finger grip, full-hand grasp (bimanual = two
plans). `optimize_grasp` then runs Adam (written out, under `jax.jit` + `lax.fori_loop`) on the
global rotation, translation and finger DOFs so that the pads reach their targets at a chosen
penetration depth, while a penalty on the signed distance of the hand vertices (a smooth
nearest-sample approximation: plane distance to the closest surface sample) keeps the rest of
the hand outside the object and above the table.

The rig is `egophi.sim.synth.hand_rig`, the plans `egophi.sim.synth.grasp_plan`; the optimizer is here.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from egophi.sim.core.rotation import axis_angle_to_matrix, matrix_to_axis_angle

# The rig and the plans are modules of their own; their names are re-exported (`grasp.<name>`).
from egophi.sim.synth.grasp_plan import (
    PLANE_ZONE,
    GraspPlan,
    SurfaceSamples,
    approx_signed_distance,
)
from egophi.sim.synth.hand_rig import HandRig, model_pose


@dataclass(frozen=True)
class GraspResult:
    """An optimized hand pose.

    Attributes:
      global_orient: (3,) axis-angle, world ← hand rest frame (about the wrist joint).
      transl: (3,) translation, metres.
      q: (Q,) finger DOFs (use `HandRig.pose` for the 45-D hand pose).
      anchor_error: (6,) distance of each anchored pad to its target, metres (0 where unused).
      max_depth: approximate deepest hand-vertex penetration, metres.
      pad_gap: (6,) approximate signed distance of each pad to the surface, metres.
      loss_terms: name -> (initial, final) value of each loss term.
    """

    global_orient: np.ndarray
    transl: np.ndarray
    q: np.ndarray
    anchor_error: np.ndarray
    max_depth: float
    pad_gap: np.ndarray
    loss_terms: dict


@functools.lru_cache(maxsize=8)
def _optimizer(parents: tuple[int, ...], iters: int):
    """Jitted Adam over (rotation increment, translation in cm, finger logits).

    The hand's arrays are inputs, not constants, so one compilation serves every hand (both
    sides, any model) with the same array shapes.
    """
    import jax
    import jax.numpy as jnp

    from egophi.sim.core.rotation import axis_angle_to_matrix_jax, matrix_to_axis_angle_jax
    from egophi.sim.hands.model import lbs_jax

    parents = np.asarray(parents)

    def pose(params, inp):
        omega, tau, z = params
        rot = inp["rotation"] @ axis_angle_to_matrix_jax(omega)
        q = inp["lower"] + inp["span"] * jax.nn.sigmoid(z)
        hand_pose = jnp.einsum("q,qjk->jk", q, inp["axes"]).reshape(1, 45)
        full = jnp.concatenate([matrix_to_axis_angle_jax(rot)[None], hand_pose], axis=1)
        hand = inp["hand"]
        verts, _ = lbs_jax(jnp.zeros((1, 1), jnp.float32), full, hand["v_template"],
                           hand["shapedirs"], hand["posedirs"], hand["J_regressor"],
                           hand["weights"], parents)
        return verts[0] + inp["transl"] + 0.01 * tau, q

    def sdf(x, pts, nrm):
        d2 = (x * x).sum(1)[:, None] - 2 * x @ pts.T + (pts * pts).sum(1)[None]
        j = jax.lax.stop_gradient(jnp.argmin(d2, axis=1))
        rel = x - pts[j]
        plane = (rel * nrm[j]).sum(1)
        dist = jnp.sqrt((rel * rel).sum(1) + 1e-12)
        return jnp.where(dist < PLANE_ZONE, plane, jnp.sign(plane) * dist)

    def loss(params, inp, pen_weight=0.2):
        v, q = pose(params, inp)
        pad = v[inp["pads"]]
        goal = inp["targets"] - inp["depth"] * inp["normals"]
        anchor = (inp["anchor"] * ((pad - goal) ** 2).sum(1)).sum() / 1e-4
        s_pad = sdf(pad, inp["points"], inp["snormals"])
        attract = (inp["attract"] * (s_pad + inp["depth"]) ** 2).sum() / 1e-4
        x = v[inp["penalty"]]
        s = sdf(x, inp["points"], inp["snormals"])
        inside = jax.nn.relu(-s - inp["depth"] - 5e-4)
        below = jax.nn.relu(inp["table_z"] + 2e-3 - x[:, 2])
        pen = ((inside**2).sum() + (below**2).sum()) / 1e-6
        prior = (((q - inp["q_prior"]) / inp["span"]) ** 2).sum()
        terms = {"anchor": anchor, "attract": attract, "penetration": pen_weight * pen,
                 "prior": 0.3 * prior, "rotation": 0.05 * (params[0] ** 2).sum()}
        return sum(terms.values()), terms

    grad = jax.grad(lambda p, inp, w: loss(p, inp, w)[0])

    def run(params, inp):
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)

        def step(i, state):
            p, m, s = state
            # Continuation: reach the targets first, then push the rest of the hand out.
            ramp = jnp.clip(2.0 * i / iters, 0.0, 1.0)
            g = grad(p, inp, 0.2 * (0.005 + 0.995 * ramp**2))
            lr = 0.004 + 0.036 * 0.5 * (1 + jnp.cos(jnp.pi * i / iters))
            m = jax.tree_util.tree_map(lambda a, b: 0.9 * a + 0.1 * b, m, g)
            s = jax.tree_util.tree_map(lambda a, b: 0.999 * a + 0.001 * b * b, s, g)
            t = i + 1.0
            p = jax.tree_util.tree_map(
                lambda x, a, b: x - lr * (a / (1 - 0.9**t)) / (jnp.sqrt(b / (1 - 0.999**t)) + 1e-8),
                p, m, s)
            return p, m, s

        p, _, _ = jax.lax.fori_loop(0, iters, step, (params, zeros, zeros))
        return p, loss(params, inp)[1], loss(p, inp)[1]

    return jax.jit(run)


def optimize_grasp(model, rig: HandRig, plan: GraspPlan, samples: SurfaceSamples,
                   table_z: float = 0.0, iters: int = 250) -> GraspResult:
    """Optimize the hand pose of one plan.

    Args:
      model: `HandModel` (full, non-PCA pose).
      rig: `build_rig(model)`.
      plan: targets and initial pose.
      samples: posed object surface samples (the same the plan was drawn from).
      table_z: table height (hand vertices are kept above it).
      iters: Adam iterations.

    Returns:
      GraspResult.
    """
    import jax.numpy as jnp

    go0 = matrix_to_axis_angle(plan.rotation)
    out = model.forward(go0[None], model_pose(model, rig.pose(plan.q_init)[None]))
    ref = out.vertices[0][rig.pad_ids[plan.reference_slots]].mean(0)
    transl0 = plan.reference_point - ref
    frac = np.clip((plan.q_init - rig.lower) / (rig.upper - rig.lower), 1e-3, 1 - 1e-3)
    params = (jnp.zeros(3, jnp.float32), jnp.zeros(3, jnp.float32),
              jnp.asarray(np.log(frac / (1 - frac)), jnp.float32))
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    hand = {"v_template": f32(model.v_template), "shapedirs": f32(model.shapedirs[:, :, :1]),
            "posedirs": f32(model.posedirs), "J_regressor": f32(model.J_regressor),
            "weights": f32(model.weights)}
    if hand["shapedirs"].shape[2] == 0:
        hand["shapedirs"] = jnp.zeros((model.num_verts, 3, 1), jnp.float32)
    inp = {"hand": hand, "axes": f32(rig.axes), "lower": f32(rig.lower),
           "span": f32(rig.upper - rig.lower), "pads": jnp.asarray(rig.pad_ids),
           "penalty": jnp.asarray(rig.penalty_ids),"rotation": f32(plan.rotation), "transl": f32(transl0), "targets": f32(plan.targets),
           "normals": f32(plan.normals), "anchor": f32(plan.anchor), "attract": f32(plan.attract),
           "depth": f32(plan.depth), "points": f32(samples.points), "snormals": f32(samples.normals),
           "q_prior": f32(plan.q_prior), "table_z": f32(table_z)}
    run = _optimizer(tuple(int(p) for p in model.parents), int(iters))
    final, start_terms, end_terms = run(params, inp)
    omega, tau, z = (np.asarray(a, np.float64) for a in final)
    rotation = plan.rotation @ axis_angle_to_matrix(omega)
    global_orient = matrix_to_axis_angle(rotation)
    transl = transl0 + 0.01 * tau
    q = rig.lower + (rig.upper - rig.lower) / (1 + np.exp(-z))
    verts = model.forward(global_orient[None], model_pose(model, rig.pose(q)[None]),
                          transl=transl[None]).vertices[0]
    goal = plan.targets - plan.depth * plan.normals
    err = np.linalg.norm(verts[rig.pad_ids] - goal, axis=1) * (plan.anchor > 0)
    depth = -approx_signed_distance(verts, samples)
    gap = approx_signed_distance(verts[rig.pad_ids], samples)
    return GraspResult(global_orient, transl, q, err, float(max(0.0, depth.max())), gap,
                       {k: (float(start_terms[k]), float(end_terms[k])) for k in end_terms})
