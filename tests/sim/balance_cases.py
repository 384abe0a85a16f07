"""Analytic equilibrium cases: a box held by flat finger pads or a palm, with penalty labels.

The box is a closed 8 x 6 x 10 cm template (mass 0.3 kg) centred at the origin; each "hand" is a
3 x 3 grid of vertices on one face. Labels put every pad vertex in contact with a penalty force of
100 N along the face's outward normal (the hand is pushed out), optionally tilted.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from egophi.sim.formats.labels import Labels
from egophi.sim.formats.sequence import Sequence

HALF = np.array([0.04, 0.03, 0.05])
MASS = 0.3
G = 9.81
FPS = 30.0
_BOX_FACES = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                       [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])


def box_corners() -> np.ndarray:
    return np.array([[(1 if k & 1 else -1), (1 if k & 2 else -1), (1 if k & 4 else -1)]
                     for k in range(8)], float) * HALF


def write_box(directory: Path, open_mesh: bool = False) -> Path:
    """Box template (metres); `open_mesh` drops the top two triangles."""
    directory.mkdir(parents=True, exist_ok=True)
    faces = np.delete(_BOX_FACES, [2, 3], axis=0) if open_mesh else _BOX_FACES
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in box_corners()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    (directory / "mesh.obj").write_text("\n".join(lines) + "\n")
    (directory / "object.json").write_text(json.dumps({"units": "m", "mass": MASS,
                                                       "moving_part": None}))
    return directory


def pad(face: str, spacing: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(9,3) vertices on a box face, (8,3) triangles, outward normal (3,)."""
    axis = {"+x": 0, "-x": 0, "+y": 1, "-y": 1, "+z": 2, "-z": 2}[face]
    sign = 1.0 if face[0] == "+" else -1.0
    u, v = [a for a in range(3) if a != axis]
    verts = np.zeros((9, 3))
    grid = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], float) * spacing
    verts[:, u], verts[:, v] = grid[:, 0], grid[:, 1]
    verts[:, axis] = sign * HALF[axis]
    faces = np.array([[a, a + 3, a + 1] for a in (0, 1, 3, 4)] + [[a + 1, a + 3, a + 4] for a in (0, 1, 3, 4)])
    normal = np.zeros(3)
    normal[axis] = sign
    return verts, faces, normal


def _rotz(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((len(angle), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1
    return R


def scenario(faces: tuple[str, str], frames: int = 9, accel=(0.0, 0.0, 0.0),
             velocity=(0.0, 0.0, 0.1), spin_accel: float = 0.0, tilt: float = 0.0,
             penalty: float = 100.0, contact_frames=None, fps: float | None = FPS):
    """A sequence and its labels: hands `faces` = (left face, right face) ("" for none).

    The box moves with trans(t) = v t + a t^2 / 2 and yaw(t) = spin_accel t^2 / 2; the pads move
    with it. `tilt` (rad) turns each penalty force on the hand towards +z, so its reaction on the
    object points into the box and down: a pinch that needs tan(tilt) < mu to lift.
    """
    t = np.arange(frames) / FPS
    trans = np.outer(t, velocity) + 0.5 * np.outer(t * t, accel)
    yaw = 0.5 * spin_accel * t * t
    R = _rotz(yaw)
    hands, labels = {}, {}
    for side, face in zip(("left", "right"), faces):
        if not face:
            v, f, n = pad("+x")
            hands[side] = (np.repeat(v[None] + 3.0, frames, 0), f, np.zeros(frames, bool))
            labels[side] = (np.zeros((frames, 9, 3), np.float32), np.zeros((frames, 9), bool))
            continue
        v, f, n = pad(face)
        posed = np.einsum("fij,vj->fvi", R, v) + trans[:, None]
        d = np.cos(tilt) * n + np.sin(tilt) * np.array([0.0, 0.0, 1.0])  # hand pushed out + up
        force = np.einsum("fij,j->fi", R, d)[:, None] * penalty * np.ones((1, 9, 1))
        contact = np.ones((frames, 9), bool)
        if contact_frames is not None:
            contact[~np.asarray(contact_frames)] = False
            force[~np.asarray(contact_frames)] = 0
        hands[side] = (posed, f, np.ones(frames, bool))
        labels[side] = (force.astype(np.float32), contact)
    from egophi.sim.core.rotation import matrix_to_axis_angle

    seq = Sequence(object="box", object_arti=np.zeros(frames), object_rot=matrix_to_axis_angle(R),
                   object_trans=trans, left_verts=hands["left"][0], right_verts=hands["right"][0],
                   left_faces=hands["left"][1], right_faces=hands["right"][1],
                   left_valid=hands["left"][2], right_valid=hands["right"][2],
                   fps=fps, gravity=np.array([0.0, 0.0, -G]))
    dist = {s: np.where(labels[s][1], -0.001, np.inf).astype(np.float32) for s in labels}
    lab = Labels(left_force=labels["left"][0], right_force=labels["right"][0],
                 left_contact=labels["left"][1], right_contact=labels["right"][1],
                 left_dist=dist["left"], right_dist=dist["right"],
                 object_force=np.zeros((frames, 8, 3), np.float32),
                 object_contact=np.zeros((frames, 8), bool), meta={"schema": "egophi-labels/1"})
    return seq, lab


def object_forces(out, side: str) -> np.ndarray:
    """(F,9,3) equilibrium forces the hand exerts ON the object."""
    return -np.asarray(out.extra[f"{side}_force_eq"], np.float64)
