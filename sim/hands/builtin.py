"""The built-in hand: our own procedural articulated hand on MANO's 16-joint tree.

Construction (all ours, deterministic, ~50 ms):

1. A skeleton in MANO's right-hand frame (wrist at +x, fingers toward -x, thumb toward +z, palm
   facing -y, back of the hand +y), ~18.5 cm from the wrist end to the middle fingertip.
2. A coarse quad *cage*: a palm box (4 columns × 3 rows, one per finger column), each finger and
   the thumb grown from one palm face by six extrusions (rings mid-bone and at every joint, then
   a shrunken cap). Extrusion keeps a closed, consistently oriented 2-manifold by construction.
3. One Catmull–Clark subdivision, then every vertex moved to its limit position: a smooth closed
   surface of ~630 vertices; quads are split along the shorter diagonal.
4. Rig: ``J_regressor`` rows are affine combinations of the vertices nearest each joint that
   reproduce the skeleton exactly; skinning weights fall off with the distance to the bone
   segments of the vertex's own finger (plus the palm), rows normalized.
5. Shape: ``shapedirs`` are exact derivatives of the whole construction with respect to five
   design parameters (overall size, palm width, finger length, finger thickness, thumb length),
   one β unit being a few per cent; directions 5..9 are zero. No pose blend shapes (P = 0).

The pose vector is MANO's: 3 global + 15 × 3 axis-angle relative rotations. ``hands_mean`` is a
mildly relaxed hand (added unless ``flat_hand_mean``, as for MANO) and ``hands_components`` an
orthonormal basis whose first rows are grasp synergies (curl, hook, opposition, spread, point).
The left hand is the mirror x → -x (faces flipped; pose axes mirror as (a_x, -a_y, -a_z)).

Steps 1–3 (the surface) are `egophi.sim.hands.surface`; the rig, shape and pose space are here.
"""

from __future__ import annotations

import dataclasses
import functools
import sys

import numpy as np

from egophi.sim.formats.sequence import SIDES
from egophi.sim.hands.model import MANO_PARENTS, HandModel
from egophi.sim.hands.surface import (
    BETA_UNITS,
    FINGERS,
    FIRST_JOINT,
    NUM_BETAS,
    TIP_ORDER,
    HandDesign,
    build_surface,
    unit_vector,
)


def _bones(joints, tip_ends):
    """Segment (start, end) owned by each joint: the bone from the joint to its child."""
    starts, stops = [], []
    child = {0: None}
    for name in FINGERS:
        j = FIRST_JOINT[name]
        tip = tip_ends[TIP_ORDER.index(name)]
        for k, end in enumerate((joints[j + 1], joints[j + 2], tip)):
            child[j + k] = end
    for j in range(16):
        starts.append(joints[j])
        stops.append(joints[j] if child[j] is None else child[j])
    return np.array(starts), np.array(stops)


def _segment_distance(p, a, b):
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
    t = np.clip(np.einsum("...k,...k->...", p - a, ab) / denom, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def skinning_weights(verts, joints, tip_ends, sigma=0.004):
    """(V, 16) smooth weights from distances to bone segments, within the nearest bone's chain.

    The palm (joint 0) is modelled as segments from the wrist to each finger's first joint.
    """
    starts, stops = _bones(joints, tip_ends)
    dist = _segment_distance(verts[:, None, :], starts[None], stops[None])  # (V, 16)
    palm = np.stack([_segment_distance(verts, joints[0], joints[FIRST_JOINT[n]]) for n in FINGERS])
    dist[:, 0] = palm.min(axis=0)
    chain_of = np.zeros(16, dtype=np.int64)
    for c, name in enumerate(FINGERS):
        chain_of[FIRST_JOINT[name]: FIRST_JOINT[name] + 3] = c + 1
    nearest = np.argmin(dist, axis=1)
    own = chain_of[nearest]
    allowed = (chain_of[None, :] == own[:, None]) | (chain_of[None, :] == 0) | (own[:, None] == 0)
    # Palm vertices (own == 0) may blend with first finger joints only, not distal bones.
    first = np.isin(np.arange(16), [0] + [FIRST_JOINT[n] for n in FINGERS])
    allowed &= ~((own[:, None] == 0) & ~first[None, :])
    excess = dist - dist.min(axis=1, keepdims=True)
    w = np.where(allowed, np.exp(-((excess / sigma) ** 2)), 0.0)
    w[w < 1e-2] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def joint_regressor(verts, joints, k=32):
    """(16, V) regressor: per joint, non-negative weights on its k nearest vertices, summing to 1,
    that reproduce the joint (to ~1e-9 m when it lies inside their hull) while staying close to
    Gaussian distance weights (as MANO's regressor, a local weighted mean of surface vertices)."""
    from scipy.optimize import nnls

    reg = np.zeros((len(joints), len(verts)))
    for j, target in enumerate(joints):
        d = np.linalg.norm(verts - target, axis=1)
        near = np.argsort(d)[:k]
        w0 = np.exp(-((d[near] / d[near].max()) ** 2) * 2.0)
        w0 /= w0.sum()
        # Constraint rows (position in metres, sum to one) weighted far above the prior rows.
        a = np.vstack([1e3 * verts[near].T, 1e1 * np.ones(k), 1e-3 * np.eye(k)])
        b = np.concatenate([1e3 * target, [1e1], 1e-3 * w0])
        w, _ = nnls(a, b, maxiter=50 * k)
        reg[j, near] = w / w.sum()
    return reg


def _flexion_axes(joints, tip_ends):
    """(15, 3) right-hand flexion axes (tip toward the palm, -y) of joints 1..15."""
    axes = np.zeros((16, 3))
    for name in FINGERS:
        j = FIRST_JOINT[name]
        tip = tip_ends[TIP_ORDER.index(name)]
        pts = [joints[j], joints[j + 1], joints[j + 2], tip]
        for k in range(3):
            direction = unit_vector(pts[k + 1] - pts[k])
            down = np.array([0.0, -1.0, 0.0]) if name != "thumb" else unit_vector([0.0, -1.0, -0.9])
            axes[j + k] = unit_vector(np.cross(direction, down))
    return axes[1:]


@functools.lru_cache(maxsize=1)
def _right_rig():
    verts, faces, joints, tips, tip_ends = build_surface()
    shapedirs = np.zeros(verts.shape + (NUM_BETAS,))
    for s, (field, unit) in enumerate(BETA_UNITS):
        eps = 0.01
        hi = build_surface(dataclasses.replace(HandDesign(), **{field: 1.0 + eps}))[0]
        lo = build_surface(dataclasses.replace(HandDesign(), **{field: 1.0 - eps}))[0]
        shapedirs[:, :, s] = (hi - lo) / (2 * eps) * unit
    axes = _flexion_axes(joints, tip_ends)
    return dict(
        verts=verts, faces=faces, joints=joints, tips=tips, tip_ends=tip_ends,
        shapedirs=shapedirs, weights=skinning_weights(verts, joints, tip_ends),
        J_regressor=joint_regressor(verts, joints), axes=axes,
    )


def finger_curl_pose(curl, side: str = "right", spread: float = 0.0) -> np.ndarray:
    """(45,) hand pose (relative to the flat hand) curling each finger about its flexion axes.

    Args:
      curl: scalar or (5,) radians per joint, fingers in TIP_ORDER (thumb, index, middle, ring,
        pinky); every joint of a finger bends by that angle.
      side: "right" or "left" (left axes are mirrored).
      spread: radians of abduction at the four fingers' first joints (positive spreads apart).

    Returns:
      (45,) axis-angle pose for `HandModel.forward` with ``flat_hand_mean=True`` (MANO's frames
      match closely enough for rough poses on MANO too).
    """
    curl = np.broadcast_to(np.asarray(curl, dtype=np.float64), (5,))
    axes = _right_rig()["axes"]
    pose = np.zeros((15, 3))
    for name in FINGERS:
        j = FIRST_JOINT[name] - 1
        pose[j: j + 3] = curl[TIP_ORDER.index(name)] * axes[j: j + 3]
    splay = {"index": 1.0, "middle": 0.2, "ring": -0.6, "pinky": -1.2}
    for name, s in splay.items():
        pose[FIRST_JOINT[name] - 1] += spread * s * np.array([0.0, 1.0, 0.0])
    pose = pose.reshape(45)
    return pose * np.tile([1.0, -1.0, -1.0], 15) if side == "left" else pose


def _synergies() -> np.ndarray:
    """(45, 45) orthonormal rows: grasp synergies first, completed by Gram–Schmidt."""
    rows = [
        finger_curl_pose(1.0),
        finger_curl_pose([0.0, 1.0, 1.0, 1.0, 1.0]),
        finger_curl_pose([1.0, 0.0, 0.0, 0.0, 0.0]),
        finger_curl_pose(0.0, spread=1.0),
        finger_curl_pose([0.5, -1.0, 1.0, 1.0, 1.0]),
    ]
    basis = np.vstack(rows + [np.eye(45)])
    q, _ = np.linalg.qr(basis.T)
    q = q[:, :45].T
    for i in range(5):  # each synergy row keeps the sign of the motion it names
        if np.dot(q[i], rows[i]) < 0:
            q[i] = -q[i]
    return q


@functools.lru_cache(maxsize=4)
def _builtin(side: str) -> HandModel:
    rig = _right_rig()
    mean = finger_curl_pose([0.15, 0.18, 0.22, 0.26, 0.30])
    components = _synergies()
    verts, faces, shapedirs = rig["verts"], rig["faces"], rig["shapedirs"]
    if side == "left":
        m = np.array([-1.0, 1.0, 1.0])
        verts = verts * m
        faces = faces[:, ::-1]
        shapedirs = shapedirs * m[None, :, None]
        sign = np.tile([1.0, -1.0, -1.0], 15)
        mean = mean * sign
        components = components * sign[None, :]
    return HandModel(
        name="builtin",
        side=side,
        v_template=verts,
        shapedirs=shapedirs,
        posedirs=np.zeros((len(verts), 3, 0)),
        J_regressor=rig["J_regressor"],
        weights=rig["weights"],
        parents=MANO_PARENTS,
        faces=faces,
        hands_components=components,
        hands_mean=mean,
        tip_vertex_ids=rig["tips"],
    )


def builtin_hand(side: str = "right", use_pca: bool = False, num_pca_comps: int = 45,
                 flat_hand_mean: bool = False) -> HandModel:
    """The built-in hand as a HandModel (options as for `egophi.sim.hands.load.load_mano`).

    Args:
      side: "right" or "left".
      use_pca: hand_pose holds PCA coefficients on `hands_components` (synergies first).
      num_pca_comps: number of PCA coefficients.
      flat_hand_mean: zero pose = flat template instead of the relaxed `hands_mean`.

    Returns:
      HandModel named "builtin".

    Raises:
      ValueError: unknown side or bad option.
    """
    if side not in SIDES:
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    model = _builtin(side)
    return model.replace(use_pca=bool(use_pca), num_pca_comps=int(num_pca_comps),
                         flat_hand_mean=bool(flat_hand_mean))


def write_obj(path, model: HandModel) -> None:
    """Write a HandModel's rest mesh as Wavefront OBJ (atomically)."""
    from egophi.sim.core.fileio import atomic_path

    lines = [f"# {model.name} {model.side} hand, metres, {model.num_verts} vertices"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in model.v_template]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in model.faces]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    """``python -m egophi.sim.hands.builtin``: print the hand's statistics, optionally write OBJ."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m egophi.sim.hands.builtin",
                                     description="Build the built-in hand and describe it.")
    parser.add_argument("--side", choices=SIDES, default="right",
                        help="which hand (default: right)")
    parser.add_argument("--obj", default=None,
                        help="write the rest mesh to this .obj file (metres; default: none)")
    args = parser.parse_args(argv)
    model = builtin_hand(args.side)
    tips = model.v_template[model.tip_vertex_ids]
    length = np.linalg.norm(tips[TIP_ORDER.index("middle")] - model.rest_joints()[0])
    if args.obj:
        try:
            write_obj(args.obj, model)
        except OSError as e:
            print(f"error: cannot write {args.obj}: {e.strerror or e}", file=sys.stderr)
            return 1
    wrote = f"; wrote {args.obj}" if args.obj else ""
    print(f"{args.side} built-in hand: {model.num_verts} vertices, {len(model.faces)} faces, "
          f"wrist to middle tip {100 * length:.1f} cm{wrote}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
