"""Anatomical parametrization of a hand (`HandRig`): finger DOFs about rest-skeleton axes.

Per finger MCP flexion / abduction, PIP and DIP flexion, and five thumb DOFs, each a rotation
about an axis derived from the rest skeleton (flexion turns a bone toward the palm normal)
within joint limits, for any `HandModel` in MANO's pose convention (`model_pose` removes the
mean pose a model adds unless `flat_hand_mean`). Named finger configurations (`HandRig.preset`)
start and regularize the grasp optimization (`egophi.sim.synth.grasp_optimize`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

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


def unit(v: np.ndarray) -> np.ndarray:
    """`v` scaled to unit length (unchanged when ~0)."""
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def orthogonal(v: np.ndarray, ref: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit component of `v` orthogonal to unit `ref` (or of `fallback` when degenerate)."""
    for cand in (v, fallback, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        w = cand - (cand @ ref) * ref
        if np.linalg.norm(w) > 1e-3:
            return unit(w)
    raise ValueError("degenerate direction")


def frame_rotation(u_hand: np.ndarray, u_world: np.ndarray, v_hand: np.ndarray,
                   v_world: np.ndarray) -> np.ndarray:
    """Rotation taking unit `u_hand` to `u_world` exactly and `v_hand` as close to `v_world`."""
    def frame(u, v):
        u = unit(u)
        v = orthogonal(v, u, np.array([0, 0, 1.0]))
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
    palm = unit(palm if model.side == "right" else -palm)
    finger_dir = unit(middle_mcp - wrist)
    pinky_dir = unit(pinky_mcp - index_mcp)

    names, axes, lower, upper = [], [], [], []
    for finger in FINGERS:
        chain = _CHAINS[finger]
        dofs = _THUMB_DOFS if finger == "thumb" else _FINGER_DOFS
        for name, k, kind, lo, hi in dofs:
            j = chain[k]
            child = joints[chain[k + 1]] if k < 2 else tip_of[finger]
            bone = unit(child - joints[j])
            if kind == "flex":
                axis = unit(np.cross(bone, palm))  # rotates the bone toward the palm normal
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
        bone = unit(tip - joints[distal])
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
    return dataclasses.replace(rig, pinch_axis=unit(v[rig.pad_ids[0]] - v[rig.pad_ids[1]]))
