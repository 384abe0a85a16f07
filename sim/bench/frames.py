"""Synthetic contact-rich frames for `egophi-sim bench` (pure numpy, seeded).

Both built-in hands (or MANO-sized 778-vertex resamplings of them) are placed against a posed
built-in object (optionally midpoint-subdivided to ~8000 vertices, the size the GPU target is
stated for): a fingertip or pad vertex sits at a signed distance drawn from a mix of
penetrating (0-10 mm), touching, near (0-20 mm) and far placements.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import SIDES

# signed-distance mix of the anchor vertex: (category, probability, low m, high m)
DISTANCE_MIX = (("penetrating", 0.35, -0.010, 0.0), ("touching", 0.2, -0.0005, 0.0005),
                ("near", 0.3, 0.0, 0.020), ("far", 0.15, 0.10, 0.30))
MANO_VERTS = 778

# ---------------------------------------------------------------------------------------------
# Geometry helpers: object subdivision, hand resampling
# ---------------------------------------------------------------------------------------------

def midpoint_subdivide(verts: np.ndarray, faces: np.ndarray, labels: list[np.ndarray]):
    """One 1-to-4 midpoint subdivision; the surface is unchanged, vertices ~x4.

    Args:
      verts: (V,3) vertices; faces: (T,3) outward triangles.
      labels: per-vertex integer arrays (V,) carried to the new vertices (first endpoint's).

    Returns:
      (verts (V+E,3), faces (4T,3), labels each (V+E,)).
    """
    V = len(verts)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(3, -1).T + V  # (T,3) midpoint ids of edges 01, 12, 20
    new_verts = np.concatenate([verts, 0.5 * (verts[uniq[:, 0]] + verts[uniq[:, 1]])])
    a, b, c = faces.T
    ab, bc, ca = inv.T
    new_faces = np.concatenate([np.stack(t, 1) for t in
                                ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return new_verts, new_faces, [np.concatenate([lab, lab[uniq[:, 0]]]) for lab in labels]


def upsample_object(obj, target_verts: int):
    """The object midpoint-subdivided the number of times that brings V_O closest to a target.

    The surface (hence the reference distance field) is unchanged, only denser: a fair stand-in
    for a scanned ~8000-vertex object.

    Args:
      obj: `ArticulatedObject`.
      target_verts: wanted vertex count (e.g. 8000).

    Returns:
      A new `ArticulatedObject` named `<name>_v<V>`.
    """
    verts, faces = np.asarray(obj.verts), np.asarray(obj.faces)
    labels = [np.asarray(obj.parts), np.asarray(obj.raw_parts)]
    while True:
        v2, f2, l2 = midpoint_subdivide(verts, faces, labels)
        if abs(np.log(len(v2) / target_verts)) >= abs(np.log(len(verts) / target_verts)):
            break
        verts, faces, labels = v2, f2, l2
    if len(verts) == obj.num_verts:
        return obj
    return dataclasses.replace(obj, name=f"{obj.name}_v{len(verts)}", verts=verts, faces=faces,
                               parts=labels[0], raw_parts=labels[1],
                               source=f"{obj.source} (midpoint-subdivided to {len(verts)} verts)")


@dataclass(frozen=True)
class EdgeSplit:
    """Resampling of a hand mesh by splitting disjoint edges at their midpoints.

    Attributes:
      edges: (E,2) int64 split edges; new vertex V+e is the midpoint of edges[e].
      faces: (T+2E,3) int64 faces of the resampled mesh (outward, as the input).
      num_verts: V+E.
    """

    edges: np.ndarray
    faces: np.ndarray
    num_verts: int

    def apply(self, verts: np.ndarray) -> np.ndarray:
        """(F,V,3) posed vertices -> (F,V+E,3)."""
        mid = 0.5 * (verts[:, self.edges[:, 0]] + verts[:, self.edges[:, 1]])
        return np.concatenate([verts, mid], axis=1)


def edge_split(verts: np.ndarray, faces: np.ndarray, num_new: int) -> EdgeSplit:
    """Split the `num_new` longest edges no two of which share a face (e.g. 634 -> 778 verts).

    Raises:
      ValueError: not enough face-disjoint edges.
    """
    faces = np.asarray(faces, np.int64)
    V = len(verts)
    if num_new <= 0:
        return EdgeSplit(np.zeros((0, 2), np.int64), faces, V)
    half = {}
    for t, f in enumerate(faces):
        for j in range(3):
            half[(int(f[j]), int(f[(j + 1) % 3]))] = t
    cand = [(a, b) for (a, b) in half if a < b and (b, a) in half]
    length = np.array([np.linalg.norm(verts[a] - verts[b]) for a, b in cand])
    used = np.zeros(len(faces), bool)
    chosen, new_faces = [], []
    for i in np.argsort(-length, kind="stable"):
        a, b = cand[i]
        t1, t2 = half[(a, b)], half[(b, a)]
        if used[t1] or used[t2]:
            continue
        used[t1] = used[t2] = True
        m = V + len(chosen)
        c = int(next(v for v in faces[t1] if v not in (a, b)))
        d = int(next(v for v in faces[t2] if v not in (a, b)))
        new_faces += [(a, m, c), (m, b, c), (b, m, d), (m, a, d)]
        chosen.append((a, b))
        if len(chosen) == num_new:
            break
    if len(chosen) < num_new:
        raise ValueError(f"only {len(chosen)} face-disjoint edges, {num_new} wanted")
    out = np.concatenate([faces[~used], np.asarray(new_faces, np.int64)])
    return EdgeSplit(np.asarray(chosen, np.int64), out, V + num_new)


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BenchFrames:
    """Synthetic frames of one object, the input every backend labels.

    Attributes:
      object:   `ArticulatedObject` (possibly upsampled).
      sequence: `Sequence` with F frames, both hands (V_H vertices each), all valid.
      category: side -> (F,) int8 index into `DISTANCE_MIX` of the hand's anchor distance.
    """

    object: object
    sequence: object
    category: dict


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,V,3) area-weighted unit vertex normals."""
    fn = np.cross(verts[:, faces[:, 1]] - verts[:, faces[:, 0]],
                  verts[:, faces[:, 2]] - verts[:, faces[:, 0]])
    n = np.zeros_like(verts)
    for j in range(3):
        np.add.at(n, (slice(None), faces[:, j]), fn)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _align(a: np.ndarray, b: np.ndarray, spin: np.ndarray) -> np.ndarray:
    """(F,3,3) rotations taking unit a to unit b, then spinning by `spin` rad about b."""
    from egophi.sim.core.rotation import axis_angle_to_matrix

    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(a * b, -1, keepdims=True)
    # anti-parallel: any axis orthogonal to a
    ortho = np.cross(a, np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    ortho /= np.linalg.norm(ortho, axis=-1, keepdims=True)
    axis = np.where(s > 1e-9, axis / np.maximum(s, 1e-12), ortho)
    r1 = axis_angle_to_matrix(axis * np.arctan2(s, c))
    return axis_angle_to_matrix(b * spin[:, None]) @ r1


def make_frames(obj, num_frames: int, seed: int = 0, hand_verts: int | None = None,
                mix=DISTANCE_MIX) -> BenchFrames:
    """Deterministic contact-rich frames: both built-in hands posed against `obj`.

    Per frame and hand: the object is articulated uniformly within `arti_range`, randomly
    rotated and translated; the hand's fingers curl randomly; an anchor vertex (a fingertip or
    one of three fixed pad vertices) is put at a random area-weighted surface point `p` with
    outward normal `n`, at `p + s n` with `s` drawn from `mix`, its vertex normal facing `-n`
    and a random spin about `n`. The rest of the hand falls where it falls: frames hold
    penetrating, touching, in-zone and far vertices.

    Args:
      obj: `ArticulatedObject`.
      num_frames: F >= 1.
      seed: RNG seed (same seed, same frames).
      hand_verts: None (built-in 634) or more, e.g. 778 (MANO-sized) by edge splitting.
      mix: (category, probability, low, high) signed-distance mix of the anchor, m.

    Returns:
      `BenchFrames`.
    """
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.hands.builtin import finger_curl_pose
    from egophi.sim.hands.load import builtin_hand

    if num_frames < 1:
        raise InputError(f"--frames must be >= 1, got {num_frames}")
    rng = np.random.default_rng(seed)
    F = int(num_frames)
    arti = rng.uniform(obj.arti_range[0], obj.arti_range[1], F)
    axis = rng.normal(size=(F, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    rot = axis * rng.uniform(0, np.pi, (F, 1))
    trans = rng.uniform(-0.1, 0.1, (F, 3))
    faces = np.asarray(obj.faces, np.int64)
    tv = np.asarray(obj.verts)[faces]  # (T,3,3) template triangles: rigid parts keep the areas
    area = np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=-1)
    tf = obj.part_transforms(arti, rot, trans)  # (F,P,4,4): pose only the sampled triangles
    probs = np.array([m[1] for m in mix], np.float64)
    hands, cats = {}, {}
    for side in SIDES:
        model = builtin_hand(side, flat_hand_mean=True)
        pose = np.stack([finger_curl_pose(rng.uniform(0.0, 0.9, 5), side, rng.uniform(-0.2, 0.2))
                         for _ in range(F)])
        hv = model.forward(np.zeros((F, 3)), pose).vertices
        hf = np.asarray(model.faces, np.int64)
        anchors = np.concatenate([model.tip_vertex_ids, rng.choice(model.num_verts, 3, False)])
        a_id = anchors[rng.integers(len(anchors), size=F)]
        a_pos = hv[np.arange(F), a_id]
        a_nrm = _vertex_normals(hv, hf)[np.arange(F), a_id]
        t = rng.choice(len(faces), size=F, p=area / area.sum())
        vid = faces[t]  # (F,3)
        T = tf[np.arange(F)[:, None], np.asarray(obj.parts)[vid]]  # (F,3,4,4)
        tri = np.einsum("fkij,fkj->fki", T[..., :3, :3], np.asarray(obj.verts)[vid]) + T[..., :3, 3]
        w = rng.dirichlet(np.ones(3), size=F)
        p = np.einsum("fi,fij->fj", w, tri)
        cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n = cr / np.linalg.norm(cr, axis=-1, keepdims=True)
        cat = rng.choice(len(mix), size=F, p=probs / probs.sum())
        lo = np.array([m[2] for m in mix])[cat]
        hi = np.array([m[3] for m in mix])[cat]
        s = rng.uniform(lo, hi)
        R = _align(a_nrm, -n, rng.uniform(0, 2 * np.pi, F))
        verts = np.einsum("fij,fvj->fvi", R, hv - a_pos[:, None]) + (p + s[:, None] * n)[:, None]
        if hand_verts is not None and hand_verts != model.num_verts:
            if hand_verts < model.num_verts:
                raise InputError(f"--hand-verts must be >= {model.num_verts}, got {hand_verts}")
            split = edge_split(np.asarray(model.v_template), hf, hand_verts - model.num_verts)
            verts, hf = split.apply(verts), split.faces
        hands[side] = (verts, hf)
        cats[side] = cat.astype(np.int8)
    seq = Sequence(object=obj.name, object_arti=arti, object_rot=rot, object_trans=trans,
                   left_verts=hands["left"][0], right_verts=hands["right"][0],
                   left_faces=hands["left"][1], right_faces=hands["right"][1],
                   name=f"bench_{obj.name}_{seed}")
    return BenchFrames(object=obj, sequence=seq, category=cats)
