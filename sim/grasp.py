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
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from egophi.sim.rotation import axis_angle_to_matrix, matrix_to_axis_angle

# Finger chains in MANO's joint order: (MCP, PIP, DIP) joints; tip slot = index into the five
# fingertips of `HandModel.tip_vertex_ids` (thumb, index, middle, ring, pinky).
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
_CHAINS = {"thumb": (13, 14, 15), "index": (1, 2, 3), "middle": (4, 5, 6), "ring": (10, 11, 12),
           "pinky": (7, 8, 9)}
PALM = 5  # pad slot of the palm; 0..4 are the fingertips in FINGERS order
NUM_SLOTS = 6

# (name, joint, axis kind, lower, upper) — limits in radians, after MANO-hand ranges of motion.
_FINGER_DOFS = (("mcp_flex", 0, "flex", -0.15, 1.45), ("mcp_abd", 0, "abd", -0.2, 0.2),
                ("pip_flex", 1, "flex", 0.0, 1.7), ("dip_flex", 2, "flex", 0.0, 1.2))
_THUMB_DOFS = (("cmc_flex", 0, "flex", -0.3, 0.9), ("cmc_abd", 0, "abd", -0.45, 0.45),
               ("cmc_twist", 0, "twist", -0.4, 0.6), ("mcp_flex", 1, "flex", -0.1, 0.9),
               ("ip_flex", 2, "flex", -0.1, 1.2))

KINDS = ("press", "pinch", "multi", "grasp")

# Finger configurations as fractions of each DOF's range, per finger (thumb has 5 DOFs).
_POSE_PRESETS = {
    "open": {"thumb": (0.35, 0.5, 0.3, 0.2, 0.15), "other": (0.15, 0.5, 0.1, 0.1)},
    "press": {"thumb": (0.5, 0.5, 0.5, 0.4, 0.4), "index": (0.2, 0.5, 0.2, 0.15),
              "other": (0.7, 0.5, 0.75, 0.55)},
    "pinch": {"thumb": (0.55, 0.4, 0.6, 0.35, 0.3), "index": (0.35, 0.5, 0.35, 0.25),
              "other": (0.55, 0.5, 0.6, 0.45)},
    "multi": {"thumb": (0.55, 0.4, 0.6, 0.35, 0.3), "index": (0.35, 0.5, 0.35, 0.25),
              "middle": (0.35, 0.5, 0.35, 0.25), "ring": (0.35, 0.5, 0.35, 0.25),
              "other": (0.5, 0.5, 0.55, 0.4)},
    "grasp": {"thumb": (0.45, 0.45, 0.5, 0.3, 0.25), "other": (0.35, 0.5, 0.35, 0.25)},
}


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def _orthogonal(v: np.ndarray, ref: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit component of `v` orthogonal to unit `ref` (or of `fallback` when degenerate)."""
    for cand in (v, fallback, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        w = cand - (cand @ ref) * ref
        if np.linalg.norm(w) > 1e-3:
            return _unit(w)
    raise ValueError("degenerate direction")


def frame_rotation(u_hand: np.ndarray, u_world: np.ndarray, v_hand: np.ndarray,
                   v_world: np.ndarray) -> np.ndarray:
    """Rotation taking unit `u_hand` to `u_world` exactly and `v_hand` as close to `v_world`."""
    def frame(u, v):
        u = _unit(u)
        v = _orthogonal(v, u, np.array([0, 0, 1.0]))
        return np.stack([u, v, np.cross(u, v)], axis=1)

    return frame(u_world, v_world) @ frame(u_hand, v_hand).T


@dataclass(frozen=True, eq=False)  # hashed by identity: the jitted optimizer is cached per rig
class HandRig:
    """Anatomical parametrization of a hand model (derived from its flat rest pose).

    Attributes:
      side: "right" | "left".
      names: (Q,) DOF names, e.g. "index.pip_flex".
      axes: (Q,15,3) each DOF's unit rotation axis in its joint's slot of the 45-D pose.
      lower: (Q,) lower limits, radians.
      upper: (Q,) upper limits, radians.
      palm_normal: (3,) unit palm normal of the rest hand (points out of the palm).
      finger_dir: (3,) unit wrist → middle-MCP direction of the rest hand.
      pinky_dir: (3,) unit index-MCP → pinky-MCP direction of the rest hand.
      pad_ids: (6,) vertex ids of the thumb, index, middle, ring, pinky tip pads and the palm.
      penalty_ids: (M,) hand vertices checked for penetration during optimization.
      pinch_axis: (3,) unit thumb-pad minus index-pad vector of the "pinch" preset, rest frame.
    """

    side: str
    names: tuple[str, ...]
    axes: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    palm_normal: np.ndarray
    finger_dir: np.ndarray
    pinky_dir: np.ndarray
    pad_ids: np.ndarray
    penalty_ids: np.ndarray
    pinch_axis: np.ndarray | None = None

    @property
    def num_dofs(self) -> int:
        return len(self.names)

    def pose(self, q: np.ndarray) -> np.ndarray:
        """(..., 45) hand pose (axis-angle of joints 1..15) from DOF values q (..., Q)."""
        return np.einsum("...q,qjk->...jk", q, self.axes).reshape(*np.shape(q)[:-1], 45)

    def preset(self, name: str) -> np.ndarray:
        """(Q,) DOF values of a named finger configuration ("open", "press", "pinch", ...)."""
        table = _POSE_PRESETS[name]
        frac = []
        for finger in FINGERS:
            frac.extend(table.get(finger, table["other"]))
        frac = np.asarray(frac)
        return self.lower + frac * (self.upper - self.lower)


def model_pose(model, pose45: np.ndarray) -> np.ndarray:
    """The `hand_pose` argument of `model.forward` that yields the full 45-D pose `pose45`.

    Undoes the mean pose the model adds when it was built without `flat_hand_mean`.
    """
    return np.asarray(pose45) - np.asarray(model.pose_mean)[3:]


def build_rig(model, max_penalty_verts: int = 1000) -> HandRig:
    """Derive the anatomical parametrization of `model` from its flat rest skeleton.

    Args:
      model: `HandModel` (MANO joint order, tips thumb..pinky in `tip_vertex_ids`).
      max_penalty_verts: cap on the vertices used by the optimization's penetration term.

    Returns:
      HandRig.

    Raises:
      ValueError: the model uses PCA poses or has a degenerate skeleton.
    """
    if getattr(model, "pca_active", False):
        raise ValueError("grasp synthesis needs a full (non-PCA) hand pose")
    joints = model.rest_joints()
    verts = np.asarray(model.v_template, np.float64)
    tips = verts[np.asarray(model.tip_vertex_ids)]
    tip_of = dict(zip(FINGERS, tips))
    wrist = joints[0]
    index_mcp, pinky_mcp, middle_mcp = joints[1], joints[7], joints[4]
    # Anatomy, not the coordinate frame, fixes the palm side: for a right hand the palm normal is
    # (index − wrist) × (pinky − wrist); mirroring flips it for a left hand.
    palm = np.cross(index_mcp - wrist, pinky_mcp - wrist)
    palm = _unit(palm if model.side == "right" else -palm)
    finger_dir = _unit(middle_mcp - wrist)
    pinky_dir = _unit(pinky_mcp - index_mcp)

    names, axes, lower, upper = [], [], [], []
    for finger in FINGERS:
        chain = _CHAINS[finger]
        dofs = _THUMB_DOFS if finger == "thumb" else _FINGER_DOFS
        for name, k, kind, lo, hi in dofs:
            j = chain[k]
            child = joints[chain[k + 1]] if k < 2 else tip_of[finger]
            bone = _unit(child - joints[j])
            if kind == "flex":
                axis = _unit(np.cross(bone, palm))  # rotates the bone toward the palm normal
            elif kind == "abd":
                axis = palm
            else:
                axis = bone
            a = np.zeros((15, 3))
            a[j - 1] = axis
            names.append(f"{finger}.{name}")
            axes.append(a)
            lower.append(lo)
            upper.append(hi)
    axes = np.stack(axes)

    weights = np.asarray(model.weights)
    pads = []
    for finger in FINGERS:
        distal = _CHAINS[finger][2]
        tip = tip_of[finger]
        bone = _unit(tip - joints[distal])
        length = np.linalg.norm(tip - joints[distal])
        cand = np.nonzero(weights[:, distal] > 0.5)[0]
        if cand.size == 0:
            pads.append(int(model.tip_vertex_ids[FINGERS.index(finger)]))
            continue
        rel = verts[cand] - tip
        score = rel @ palm - 0.5 * np.abs(rel @ bone + 0.35 * length)
        pads.append(int(cand[np.argmax(score)]))
    centre = 0.5 * (wrist + middle_mcp)
    rel = verts - centre
    lateral = rel - np.outer(rel @ palm, palm)
    score = rel @ palm - 2.0 * np.linalg.norm(lateral, axis=1)
    pads.append(int(np.argmax(score)))

    step = max(1, int(np.ceil(len(verts) / max_penalty_verts)))
    penalty = np.unique(np.concatenate([np.arange(0, len(verts), step), pads]))
    rig = HandRig(model.side, tuple(names), axes, np.array(lower), np.array(upper), palm,
                  finger_dir, pinky_dir, np.array(pads), penalty)
    v = model.forward(np.zeros((1, 3)), model_pose(model, rig.pose(rig.preset("pinch"))[None])).vertices[0]
    return dataclasses.replace(rig, pinch_axis=_unit(v[rig.pad_ids[0]] - v[rig.pad_ids[1]]))


@dataclass(frozen=True)
class SurfaceSamples:
    """Area-uniform samples of the posed object surface.

    Attributes:
      points: (S,3) world points, metres.
      normals: (S,3) outward unit normals.
      part: (S,) object part of each sample.
    """

    points: np.ndarray
    normals: np.ndarray
    part: np.ndarray


def sample_surface(rng: np.random.Generator, verts: np.ndarray, faces: np.ndarray,
                   face_parts: np.ndarray, count: int = 2048) -> SurfaceSamples:
    """Draw `count` area-uniform surface samples of a posed mesh (V,3)/(T,3)."""
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise ValueError("object mesh has zero area")
    face = rng.choice(len(faces), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkd->nd", bary, tri[face])
    normals = cross[face] / np.maximum(2 * area[face], 1e-20)[:, None]
    return SurfaceSamples(points, normals, np.asarray(face_parts)[face])


# Within this distance of their nearest sample, points use the sample's tangent-plane distance
# (exact on flat faces, between samples); farther out the distance to the sample, signed by the
# plane (a far point behind a sample's plane is not inside the object).
_PLANE_ZONE = 0.01


def approx_signed_distance(points: np.ndarray, samples: SurfaceSamples) -> np.ndarray:
    """Approximate signed distance of points (N,3) to the sampled surface (negative inside)."""
    d2 = (points**2).sum(1)[:, None] - 2 * points @ samples.points.T + (samples.points**2).sum(1)[None]
    j = np.argmin(d2, axis=1)
    rel = points - samples.points[j]
    plane = np.einsum("nd,nd->n", rel, samples.normals[j])
    dist = np.linalg.norm(rel, axis=1)
    return np.where(dist < _PLANE_ZONE, plane, np.sign(plane) * dist)


@dataclass(frozen=True)
class GraspPlan:
    """Contact targets and initial pose of one hand for one touch.

    Attributes:
      kind: one of KINDS.
      side: "right" | "left".
      part: object part touched (the hand follows that part when the object articulates).
      targets: (6,3) pad targets (surface points), world, per slot (FINGERS, then palm).
      normals: (6,3) outward surface normals at the targets.
      anchor: (6,) weight of "reach this target point" per slot.
      attract: (6,) weight of "touch the surface anywhere" per slot.
      depth: target penetration of the pads, metres (0 – 5 mm).
      rotation: (3,3) initial global rotation (world ← hand rest frame).
      q_init: (Q,) initial finger DOFs.
      q_prior: (Q,) finger DOFs the optimization is pulled toward.
      reference_slots: (K,) slots whose mean is placed at `reference_point` initially.
      reference_point: (3,) where the initial pose puts those pads.
      retreat: (3,) unit direction the hand comes from and leaves along.
    """

    kind: str
    side: str
    part: int
    targets: np.ndarray
    normals: np.ndarray
    anchor: np.ndarray
    attract: np.ndarray
    depth: float
    rotation: np.ndarray
    q_init: np.ndarray
    q_prior: np.ndarray
    reference_slots: np.ndarray
    reference_point: np.ndarray
    retreat: np.ndarray


def _antipode(samples: SurfaceSamples, i: int, max_width: float, min_width: float = 0.0) -> int | None:
    """Sample across the object from sample i (normal about −n_i, on the line p_i − t n_i)."""
    p, n = samples.points[i], samples.normals[i]
    rel = samples.points - p
    along = -(rel @ n)
    lateral = np.linalg.norm(rel + np.outer(along, n), axis=1)
    ok = (samples.normals @ n < -0.75) & (along > max(min_width, 1e-3)) & (along < max_width)
    if not ok.any():
        return None
    cost = np.where(ok, lateral + 0.1 * along, np.inf)
    return int(np.argmin(cost))


def plan_grasp(rng: np.random.Generator, rig: HandRig, samples: SurfaceSamples, kind: str,
               facing: np.ndarray, part: int | None = None, avoid: np.ndarray | None = None,
               table_z: float = 0.0, max_depth: float = 0.005) -> GraspPlan | None:
    """Choose contact targets and an initial pose for one hand.

    Args:
      rng: random generator.
      rig: the hand's rig.
      samples: posed object surface samples.
      kind: "press" | "pinch" | "multi" | "grasp".
      facing: (3,) unit horizontal direction the person looks along (from the camera).
      part: restrict targets to this object part when it has candidates.
      avoid: (3,) a point to stay away from (the other hand's target), or None.
      table_z: table height; targets near it are not used.
      max_depth: upper bound of the drawn pad penetration, metres.

    Returns:
      GraspPlan, or None when the object offers no suitable target for this kind.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown grasp kind {kind!r} (have {KINDS})")
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(facing, up)
    centre = samples.points.mean(0)
    pts, nrm = samples.points, samples.normals
    # Reachable: not the underside, clear of the table (thin objects: their upper part), not
    # turned away from the person, on this hand's side of the object — relaxed in that order
    # of importance when the object offers nothing.
    clearance = min(0.01, 0.6 * float(pts[:, 2].max() - table_z))
    ok = (nrm @ up > -0.3) & (pts[:, 2] > table_z + clearance)
    side_sign = 1.0 if rig.side == "right" else -1.0
    for extra in ((nrm @ facing < 0.6) & (side_sign * ((pts - centre) @ right) > -0.01),
                  nrm @ facing < 0.6):
        if (ok & extra).sum() > 10:
            ok &= extra
            break
    if part is not None and (ok & (samples.part == part)).sum() > 10:
        ok &= samples.part == part
    if avoid is not None:
        # The other hand's target: stay 8 cm away, preferably on the other side of the object
        # (the hand bodies would otherwise overlap; hand-hand contact is not modelled).
        far = np.linalg.norm(pts - avoid, axis=1) > 0.08
        away = (avoid - centre) * np.array([1.0, 1.0, 0.0])
        opposite = far & (((pts - centre) * np.array([1.0, 1.0, 0.0])) @ away < 0)
        for extra in (opposite, far):
            if (ok & extra).sum() > 10:
                ok &= extra
                break
    if kind == "grasp":
        top = ok & (nrm @ up > 0.7)
        if top.sum() > 10:
            ok = top
    cand = np.nonzero(ok)[0]
    if cand.size == 0:
        return None

    depth = float(rng.uniform(0.0, max_depth))
    targets = np.zeros((NUM_SLOTS, 3))
    normals = np.zeros((NUM_SLOTS, 3))
    anchor = np.zeros(NUM_SLOTS)
    attract = np.zeros(NUM_SLOTS)
    for _ in range(20):
        i = int(rng.choice(cand))
        p1, n1 = pts[i], nrm[i]
        j = None
        if kind in ("pinch", "multi"):
            j = _antipode(samples, i, max_width=0.085, min_width=0.002)
            if j is None:
                continue
        break
    else:
        return None
    # Fingers point away from the person and downward: along the facing direction on a top face,
    # down on a face turned to the person, forward-down on a side face.
    tangent = _orthogonal(facing - 0.7 * up, n1, -up)
    index, thumb = FINGERS.index("index"), FINGERS.index("thumb")
    retreat = _unit(n1 - 0.6 * facing + 0.4 * up)
    if kind == "press":
        finger_w = _unit(tangent - 0.9 * n1)
        palm_w = _orthogonal(-n1, finger_w, -up)
        rotation = frame_rotation(rig.palm_normal, palm_w, rig.finger_dir, finger_w)
        targets[index], normals[index], anchor[index] = p1, n1, 1.0
        ref_slots, ref_point = [index], p1 + 0.012 * n1
        preset = "press"
    elif kind in ("pinch", "multi"):
        p2, n2 = pts[j], nrm[j]
        axis_w = _unit(p2 - p1)
        # The preset hand's index-to-thumb pad direction (rest frame) goes onto the pinch axis.
        rotation = frame_rotation(rig.pinch_axis, axis_w, rig.finger_dir, _orthogonal(facing, axis_w, up))
        targets[index], normals[index], anchor[index] = p1, n1, 1.0
        targets[thumb], normals[thumb], anchor[thumb] = p2, n2, 1.0
        if kind == "multi":
            spread = rotation @ rig.pinky_dir
            for k, finger in enumerate(("middle", "ring")[: int(rng.integers(1, 3))], start=1):
                want = p1 + 0.019 * k * spread
                same = np.nonzero(nrm @ n1 > 0.8)[0]
                s = same[np.argmin(np.linalg.norm(pts[same] - want, axis=1))]
                f = FINGERS.index(finger)
                targets[f], normals[f], anchor[f] = pts[s], nrm[s], 1.0
        ref_slots = list(np.nonzero(anchor)[0])
        ref_point = targets[ref_slots].mean(0) - 0.01 * _unit(centre - targets[ref_slots].mean(0))
        retreat = _unit(_orthogonal(-facing, axis_w, up) + 0.5 * up)
        preset = kind
    else:  # grasp: palm on the surface, fingers close onto it
        palm_w = -n1
        rotation = frame_rotation(rig.palm_normal, palm_w, rig.finger_dir, tangent)
        # The palm only roughly (knuckles and thenar keep it from lying flush); every pad is
        # pulled onto the surface wherever it lands.
        targets[PALM], normals[PALM], anchor[PALM] = p1, n1, 0.3
        attract[:] = 1.0
        ref_slots, ref_point = [PALM], p1 + 0.015 * n1
        preset = "grasp"
    q_prior = rig.preset(preset)
    q_init = 0.5 * (q_prior + rig.preset("open"))
    part_id = int(samples.part[i])
    return GraspPlan(kind, rig.side, part_id, targets, normals, anchor, attract, depth, rotation,
                     q_init, q_prior, np.array(ref_slots), ref_point, retreat)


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

    from egophi.sim.hands import lbs_jax
    from egophi.sim.rotation import axis_angle_to_matrix_jax, matrix_to_axis_angle_jax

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
        return jnp.where(dist < _PLANE_ZONE, plane, jnp.sign(plane) * dist)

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
