"""Where a hand touches the object: surface samples, contact targets and an initial pose.

A `GraspPlan` names contact targets on the posed object surface (fingertip and palm pads;
points and outward normals) for one of the touch types of EgoPHI's real capture — single-finger
press, two-finger pinch, multi-finger grip, full-hand grasp (bimanual = two plans) — with the
initial pose and finger configuration the optimizer (`egophi.sim.synth.grasp_optimize`) starts from.
`approx_signed_distance` is the smooth nearest-sample distance the optimizer penalizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egophi.sim.synth.hand_rig import (
    FINGERS,
    NUM_SLOTS,
    PALM,
    HandRig,
    frame_rotation,
    orthogonal,
    unit,
)

KINDS = ("press", "pinch", "multi", "grasp")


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
PLANE_ZONE = 0.01


def approx_signed_distance(points: np.ndarray, samples: SurfaceSamples) -> np.ndarray:
    """Approximate signed distance of points (N,3) to the sampled surface (negative inside)."""
    d2 = (points**2).sum(1)[:, None] - 2 * points @ samples.points.T + (samples.points**2).sum(1)[None]
    j = np.argmin(d2, axis=1)
    rel = points - samples.points[j]
    plane = np.einsum("nd,nd->n", rel, samples.normals[j])
    dist = np.linalg.norm(rel, axis=1)
    return np.where(dist < PLANE_ZONE, plane, np.sign(plane) * dist)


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
    cand = _candidates(rig, samples, kind, facing, part, avoid, table_z)
    if cand.size == 0:
        return None
    depth = float(rng.uniform(0.0, max_depth))
    for _ in range(20):
        i = int(rng.choice(cand))
        j = None
        if kind in ("pinch", "multi"):
            j = _antipode(samples, i, max_width=0.085, min_width=0.002)
            if j is None:
                continue
        break
    else:
        return None
    pads = _Pads()
    rotation, ref_slots, ref_point, retreat = _place(rng, rig, samples, kind, facing, i, j, pads)
    q_prior = rig.preset(kind)
    q_init = 0.5 * (q_prior + rig.preset("open"))
    return GraspPlan(kind, rig.side, int(samples.part[i]), pads.targets, pads.normals,
                     pads.anchor, pads.attract, depth, rotation, q_init, q_prior,
                     np.array(ref_slots), ref_point, retreat)


def _candidates(rig: HandRig, samples: SurfaceSamples, kind: str, facing: np.ndarray,
                part: int | None, avoid: np.ndarray | None, table_z: float) -> np.ndarray:
    """Indices of the samples a hand may target for `kind`.

    Reachable: not the underside, clear of the table (thin objects: their upper part), not
    turned away from the person, on this hand's side of the object — relaxed in that order of
    importance when the object offers nothing.
    """
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(facing, up)
    centre = samples.points.mean(0)
    pts, nrm = samples.points, samples.normals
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
    return np.nonzero(ok)[0]


class _Pads:
    """Per-slot targets, normals and weights of a plan being built."""

    def __init__(self):
        self.targets, self.normals = np.zeros((NUM_SLOTS, 3)), np.zeros((NUM_SLOTS, 3))
        self.anchor, self.attract = np.zeros(NUM_SLOTS), np.zeros(NUM_SLOTS)

    def anchor_at(self, slot: int, point, normal, weight: float = 1.0) -> None:
        self.targets[slot], self.normals[slot], self.anchor[slot] = point, normal, weight


def _place(rng, rig: HandRig, samples: SurfaceSamples, kind: str, facing: np.ndarray, i: int,
           j: int | None, pads: _Pads):
    """Pad targets (into `pads`) and the initial pose of a plan on sample `i` (and `j`).

    Returns:
      (rotation (3,3), reference slots, reference point (3,), retreat direction (3,)).
    """
    up = np.array([0.0, 0.0, 1.0])
    pts, nrm = samples.points, samples.normals
    p1, n1 = pts[i], nrm[i]
    # Fingers point away from the person and downward: along the facing direction on a top face,
    # down on a face turned to the person, forward-down on a side face.
    tangent = orthogonal(facing - 0.7 * up, n1, -up)
    index, thumb = FINGERS.index("index"), FINGERS.index("thumb")
    retreat = unit(n1 - 0.6 * facing + 0.4 * up)
    if kind == "press":
        finger_w = unit(tangent - 0.9 * n1)
        palm_w = orthogonal(-n1, finger_w, -up)
        rotation = frame_rotation(rig.palm_normal, palm_w, rig.finger_dir, finger_w)
        pads.anchor_at(index, p1, n1)
        return rotation, [index], p1 + 0.012 * n1, retreat
    if kind in ("pinch", "multi"):
        p2, n2 = pts[j], nrm[j]
        axis_w = unit(p2 - p1)
        # The preset hand's index-to-thumb pad direction (rest frame) goes onto the pinch axis.
        rotation = frame_rotation(rig.pinch_axis, axis_w, rig.finger_dir, orthogonal(facing, axis_w, up))
        pads.anchor_at(index, p1, n1)
        pads.anchor_at(thumb, p2, n2)
        if kind == "multi":
            spread = rotation @ rig.pinky_dir
            for k, finger in enumerate(("middle", "ring")[: int(rng.integers(1, 3))], start=1):
                want = p1 + 0.019 * k * spread
                same = np.nonzero(nrm @ n1 > 0.8)[0]
                s = same[np.argmin(np.linalg.norm(pts[same] - want, axis=1))]
                pads.anchor_at(FINGERS.index(finger), pts[s], nrm[s])
        ref_slots = list(np.nonzero(pads.anchor)[0])
        centre = samples.points.mean(0)
        mean = pads.targets[ref_slots].mean(0)
        ref_point = mean - 0.01 * unit(centre - mean)
        return rotation, ref_slots, ref_point, unit(orthogonal(-facing, axis_w, up) + 0.5 * up)
    # grasp: palm on the surface, fingers close onto it
    rotation = frame_rotation(rig.palm_normal, -n1, rig.finger_dir, tangent)
    # The palm only roughly (knuckles and thenar keep it from lying flush); every pad is
    # pulled onto the surface wherever it lands.
    pads.anchor_at(PALM, p1, n1, 0.3)
    pads.attract[:] = 1.0
    return rotation, [PALM], p1 + 0.015 * n1, retreat
