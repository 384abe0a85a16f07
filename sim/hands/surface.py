"""The surface of the built-in hand: skeleton, quad cage, Catmull–Clark limit surface.

Steps 1–3 of the construction described in `egophi.sim.hands.builtin`: a skeleton in MANO's
right-hand frame from the `HandDesign` parameters, a coarse quad cage grown from a palm box, one
Catmull–Clark subdivision with every vertex moved to its limit position, quads split along the
shorter diagonal (`build_surface`). Pure numpy, deterministic.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Finger names in MANO joint order (joints 1-3, 4-6, 7-9, 10-12, 13-15).
FINGERS = ("index", "middle", "pinky", "ring", "thumb")
FIRST_JOINT = {"index": 1, "middle": 4, "pinky": 7, "ring": 10, "thumb": 13}
# Palm columns from -z to +z.
COLUMNS = ("pinky", "ring", "middle", "index")
TIP_ORDER = ("thumb", "index", "middle", "ring", "pinky")  # smplx's tip order
_CC_ROUND = 0.93  # limit-surface radius of a square Catmull–Clark ring / cage half-width
NUM_BETAS = 10


@dataclasses.dataclass(frozen=True)
class HandDesign:
    """Design parameters of the procedural hand (metres, radians); defaults = betas 0.

    Fields:
      size:             overall scale factor.
      palm_width:       scale of the palm and finger spacing across (z).
      finger_length:    scale of the four fingers' bone lengths.
      finger_thickness: scale of all finger and thumb radii.
      thumb_length:     scale of the thumb's bone lengths.
    """

    size: float = 1.0
    palm_width: float = 1.0
    finger_length: float = 1.0
    finger_thickness: float = 1.0
    thumb_length: float = 1.0


# β unit per design parameter (relative change of that parameter for betas[i] = 1).
BETA_UNITS = (
    ("size", 0.04),
    ("palm_width", 0.05),
    ("finger_length", 0.05),
    ("finger_thickness", 0.08),
    ("thumb_length", 0.06),
)

_PALM_LENGTH = 0.095  # wrist joint to middle MCP
_MCP_XZ = {"index": (0.005, 0.026), "middle": (0.0, 0.004), "ring": (0.008, -0.017),
           "pinky": (0.022, -0.035)}
_LENGTHS = {"index": (0.037, 0.024, 0.022), "middle": (0.041, 0.027, 0.023),
            "ring": (0.038, 0.026, 0.022), "pinky": (0.030, 0.020, 0.020),
            "thumb": (0.042, 0.032, 0.028)}
_SPLAY_DEG = {"index": 5.0, "middle": 1.0, "ring": -4.0, "pinky": -9.0}
_RADIUS = {"index": 0.0094, "middle": 0.0097, "ring": 0.0091, "pinky": 0.0081, "thumb": 0.0112}
# Radius multipliers of the six extruded rings (mid-bone 1, joint 2, mid 2, joint 3, mid 3, cap).
_FINGER_PROFILE = (0.96, 0.90, 0.87, 0.83, 0.82, 0.50)
_THUMB_PROFILE = (1.30, 1.02, 0.96, 0.92, 0.90, 0.52)
_THUMB_CMC = (0.080, -0.006, 0.020)
_THUMB_DIRS = ((-0.55, -0.25, 0.80), (-0.75, -0.25, 0.62), (-0.85, -0.22, 0.48))


def unit_vector(v):
    """`v` scaled to unit length (float64)."""
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _skeleton(d: HandDesign):
    """Joints (16, 3), tip ends (5 in FINGERS order, 3) and per-bone directions."""
    joints = np.zeros((16, 3))
    joints[0] = [_PALM_LENGTH, 0.0, 0.0]
    ends, dirs = {}, {}
    for name in ("index", "middle", "pinky", "ring"):
        x, z = _MCP_XZ[name]
        a = np.deg2rad(_SPLAY_DEG[name])
        direction = np.array([-np.cos(a), 0.0, np.sin(a)])
        p = np.array([x, 0.0, z * d.palm_width])
        j = FIRST_JOINT[name]
        joints[j] = p
        lengths = np.array(_LENGTHS[name]) * d.finger_length
        for k in range(3):
            p = p + lengths[k] * direction
            if k < 2:
                joints[j + k + 1] = p
        ends[name] = p
        dirs[name] = [direction] * 3
    cmc = np.array(_THUMB_CMC) * np.array([1.0, 1.0, d.palm_width])
    j = FIRST_JOINT["thumb"]
    joints[j] = cmc
    p = cmc
    tdirs = [unit_vector(v) for v in _THUMB_DIRS]
    for k in range(3):
        p = p + _LENGTHS["thumb"][k] * d.thumb_length * tdirs[k]
        if k < 2:
            joints[j + k + 1] = p
    ends["thumb"] = p
    dirs["thumb"] = tdirs
    return joints, ends, dirs


def _rotate_between(a, b):
    """Rotation matrix taking unit vector a to unit vector b (minimal angle)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


class _Cage:
    """A closed quad mesh grown by extrusion (faces CCW seen from outside)."""

    def __init__(self, verts, quads):
        self.verts = [np.asarray(v, dtype=np.float64) for v in verts]
        self.quads = [list(q) for q in quads]

    def extrude(self, face: int, corners: np.ndarray) -> None:
        old = self.quads[face]
        new = list(range(len(self.verts), len(self.verts) + 4))
        self.verts.extend(np.asarray(corners, dtype=np.float64))
        for i in range(4):
            a, b = old[i], old[(i + 1) % 4]
            self.quads.append([a, b, new[(i + 1) % 4], new[i]])
        self.quads[face] = new


def _grow_limb(cage, face, u0, centres, tangents, half_u, half_v):
    """Extrude `face` through rings at `centres` with a rotation-minimizing cross-section frame."""
    base = np.array([cage.verts[i] for i in cage.quads[face]])
    c0 = base.mean(axis=0)
    n0 = unit_vector(np.cross(base[1] - base[0], base[2] - base[1]))
    u = unit_vector(u0 - np.dot(u0, n0) * n0)
    v = np.cross(n0, u)
    su = np.sign((base - c0) @ u)
    sv = np.sign((base - c0) @ v)
    t_prev = n0
    for centre, t, hu, hv in zip(centres, tangents, half_u, half_v):
        rot = _rotate_between(t_prev, t)
        u, v, t_prev = rot @ u, rot @ v, t
        corners = centre + (su[:, None] * hu) * u + (sv[:, None] * hv) * v
        cage.extrude(face, corners)


def _build_cage(d: HandDesign):
    """Coarse cage, skeleton and the face index of each fingertip cap (FINGERS order)."""
    joints, ends, dirs = _skeleton(d)
    # Palm columns: boundaries between adjacent MCPs, outer edges beyond the side fingers.
    zs = [_MCP_XZ[n][1] * d.palm_width for n in COLUMNS]
    rad = {n: _RADIUS[n] * d.finger_thickness for n in _RADIUS}
    zb = [zs[0] - 1.35 * rad["pinky"]] + [0.5 * (a + b) for a, b in zip(zs, zs[1:])]
    zb += [zs[-1] + 1.3 * rad["index"]]
    xs = [_MCP_XZ[n][0] for n in COLUMNS]
    xb = [xs[0] + 0.003] + [0.5 * (a + b) for a, b in zip(xs, xs[1:])] + [xs[-1] + 0.002]
    xb = np.array(xb) - 0.004  # distal face just beyond the MCP joints
    x_wrist = _PALM_LENGTH + 0.013
    half_t = np.array([0.0150, 0.0142, 0.0132, 0.0118]) * (0.5 + 0.5 * d.finger_thickness)
    z_scale = np.array([0.80, 0.94, 1.0, 1.0])
    z_mid = 0.5 * (zb[0] + zb[-1])
    idx = {}
    verts = []
    for layer, sy in ((0, 1.0), (1, -1.0)):  # 0 dorsal (+y), 1 palmar (-y)
        for r in range(4):
            for c in range(5):
                x = x_wrist + (xb[c] - x_wrist) * r / 3.0
                z = z_mid + (zb[c] - z_mid) * z_scale[r]
                idx[layer, r, c] = len(verts)
                verts.append([x, sy * half_t[r], z])
    verts = np.array(verts) * 1.0
    quads, finger_face = [], {}
    for r in range(3):
        for c in range(4):
            quads.append([idx[0, r, c], idx[0, r, c + 1], idx[0, r + 1, c + 1], idx[0, r + 1, c]])
            quads.append([idx[1, r, c], idx[1, r + 1, c], idx[1, r + 1, c + 1], idx[1, r, c + 1]])
    for c in range(4):
        finger_face[COLUMNS[c]] = len(quads)
        quads.append([idx[0, 3, c], idx[0, 3, c + 1], idx[1, 3, c + 1], idx[1, 3, c]])
        quads.append([idx[0, 0, c], idx[1, 0, c], idx[1, 0, c + 1], idx[0, 0, c + 1]])
    for r in range(3):
        if r == 0:
            finger_face["thumb"] = len(quads)
        quads.append([idx[0, r, 4], idx[0, r + 1, 4], idx[1, r + 1, 4], idx[1, r, 4]])
        quads.append([idx[0, r, 0], idx[1, r, 0], idx[1, r + 1, 0], idx[0, r + 1, 0]])
    quads = _orient_outward(verts, quads)
    cage = _Cage(verts, quads)
    for name in FINGERS:
        j = FIRST_JOINT[name]
        pts = [joints[j], joints[j + 1], joints[j + 2], ends[name]]
        bone_dirs = dirs[name]
        if name == "thumb":
            profile, u0, cap_push = _THUMB_PROFILE, np.array([-1.0, 0.0, 0.0]), 0.25
        else:
            profile, u0, cap_push = _FINGER_PROFILE, np.array([0.0, 0.0, 1.0]), 0.25
        r0 = rad[name] / _CC_ROUND
        centres, tangents = [], []
        for k in range(3):
            frac = 0.5 if k < 2 else 0.45
            centres.append(pts[k] + frac * (pts[k + 1] - pts[k]))
            tangents.append(bone_dirs[k])
            if k < 2:
                centres.append(pts[k + 1])
                tangents.append(unit_vector(bone_dirs[k] + bone_dirs[k + 1]))
        centres.append(ends[name] + cap_push * rad[name] * bone_dirs[2])
        tangents.append(bone_dirs[2])
        half_u = [r0 * s for s in profile]
        half_v = [0.88 * r0 * s for s in profile]
        _grow_limb(cage, finger_face[name], u0, centres, tangents, half_u, half_v)
    return np.array(cage.verts), np.array(cage.quads, dtype=np.int64), finger_face, joints, ends


def _orient_outward(verts, quads):
    """Flip palm-box quads whose normal points toward the box centre (the box is convex)."""
    centre = verts.mean(axis=0)
    out = []
    for q in quads:
        p = verts[q]
        n = np.cross(p[2] - p[0], p[3] - p[1])
        out.append(q if np.dot(n, p.mean(axis=0) - centre) > 0 else q[::-1])
    return out


def catmull_clark(verts: np.ndarray, quads: np.ndarray):
    """One Catmull–Clark step on a closed quad mesh.

    Args:
      verts: (N, 3) vertices.
      quads: (F, 4) int quads, consistently oriented.

    Returns:
      (verts (N + E + F, 3) ordered [moved old vertices, edge points, face points],
       quads (4F, 4) with the input orientation).
    """
    n, nf = len(verts), len(quads)
    face_pts = verts[quads].mean(axis=1)
    e = np.stack([quads, np.roll(quads, -1, axis=1)], axis=-1).reshape(-1, 2)  # (4F, 2)
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    ne = len(uniq)
    face_of = np.repeat(np.arange(nf), 4)
    edge_face_sum = np.zeros((ne, 3))
    np.add.at(edge_face_sum, inv, face_pts[face_of])
    edge_pts = (verts[uniq[:, 0]] + verts[uniq[:, 1]] + edge_face_sum) / 4.0
    valence = np.bincount(uniq.reshape(-1), minlength=n).astype(np.float64)
    q_sum = np.zeros((n, 3))
    np.add.at(q_sum, quads.reshape(-1), np.repeat(face_pts, 4, axis=0))
    r_sum = np.zeros((n, 3))
    mid = 0.5 * (verts[uniq[:, 0]] + verts[uniq[:, 1]])
    np.add.at(r_sum, uniq[:, 0], mid)
    np.add.at(r_sum, uniq[:, 1], mid)
    vn = valence[:, None]
    moved = (q_sum / vn + 2.0 * r_sum / vn + (vn - 3.0) * verts) / vn
    new_verts = np.concatenate([moved, edge_pts, face_pts])
    e_idx = n + inv.reshape(nf, 4)  # edge i of face f joins corner i and i+1
    f_idx = n + ne + np.arange(nf)
    new_quads = []
    for i in range(4):
        new_quads.append(np.stack([quads[:, i], e_idx[:, i], f_idx, e_idx[:, (i - 1) % 4]], 1))
    return new_verts, np.concatenate(new_quads)


def limit_positions(verts: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Catmull–Clark limit positions of an all-quad closed mesh's vertices.

    ``(n² v + 4 Σ edge neighbours + Σ diagonal neighbours) / (n (n + 5))`` per vertex of valence n.
    """
    n = len(verts)
    edge_sum = np.zeros((n, 3))
    diag_sum = np.zeros((n, 3))
    for i in range(4):
        a, b, c = quads[:, i], quads[:, (i + 1) % 4], quads[:, (i + 2) % 4]
        np.add.at(edge_sum, a, verts[b])  # on a closed mesh each edge is a→b in exactly one face
        np.add.at(diag_sum, a, verts[c])
    valence = np.bincount(quads.reshape(-1), minlength=n).astype(np.float64)[:, None]
    return (valence**2 * verts + 4.0 * edge_sum + diag_sum) / (valence * (valence + 5.0))


def _triangulate(verts, quads):
    d02 = np.linalg.norm(verts[quads[:, 0]] - verts[quads[:, 2]], axis=1)
    d13 = np.linalg.norm(verts[quads[:, 1]] - verts[quads[:, 3]], axis=1)
    a = d02 <= d13
    t1 = np.where(a[:, None], quads[:, [0, 1, 2]], quads[:, [0, 1, 3]])
    t2 = np.where(a[:, None], quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])
    return np.concatenate([t1, t2]).astype(np.int64)


def build_surface(design: HandDesign = HandDesign()):
    """Right-hand surface and skeleton for a design.

    Returns:
      verts (V, 3), faces (T, 3) int64, joints (16, 3), tip_vertex_ids (5,) in TIP_ORDER,
      tip ends (5, 3) in TIP_ORDER.
    """
    cverts, cquads, finger_face, joints, ends = _build_cage(design)
    n_c = len(cverts)
    n_e = len(np.unique(np.sort(np.stack([cquads, np.roll(cquads, -1, 1)], -1).reshape(-1, 2), 1),
                        axis=0))
    verts, quads = catmull_clark(cverts, cquads)
    verts = limit_positions(verts, quads)
    faces = _triangulate(verts, quads)
    tips = np.array([n_c + n_e + finger_face[n] for n in TIP_ORDER], dtype=np.int64)
    tip_ends = np.array([ends[n] for n in TIP_ORDER])
    return verts * design.size, faces, joints * design.size, tips, tip_ends * design.size
