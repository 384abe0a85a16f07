"""Two reference predictors that `evaluate` scores on the same frames as the network.

- Constant (mean) predictor: every frame gets the train split's per-vertex contact frequency as
  its contact probability and the per-vertex mean normalized force magnitude as its force.
- Geometric proximity: the label rule of DESIGN.md applied to the meshes as posed (under the
  network's predicted object pose, or the ground-truth pose when evaluating without a model):
  a hand vertex is in contact when its signed distance to the object is below tau = 2.5 mm, an
  object vertex when it lies within tau of a hand (or inside one) or receives force; forces
  follow the penalty law `f = k max(0, delta - s) n` on in-contact hand vertices and their
  reactions are spread to the object triangle's vertices barycentrically.

Signed distances use `egophi.sim.physics.contact.reference_query` (exact float64 point-to-mesh, the
`reference` label backend), or trimesh's closest point with the sign of the closest face's
normal where that module is absent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egophi.learn.data.dataset import MESHES, DatasetStats
from egophi.sim.formats.sequence import SIDES


@dataclass(frozen=True)
class ProximityParams:
    """Label parameters of the proximity baseline (DESIGN.md defaults).

    Attributes:
      stiffness: spring constant k, N/m.
      zone: contact distance delta, m.
      tau: contact threshold on the signed distance, m.
    """

    stiffness: float = 5000.0
    zone: float = 0.02
    tau: float = 0.0025


@dataclass(frozen=True)
class SurfaceDistance:
    """Signed distance of points to a triangle mesh.

    Attributes:
      dist: (N,) signed distance, m, negative inside.
      normal: (N,3) outward unit normal of the mesh at the closest point.
      triangle: (N,) index of the closest triangle.
      bary: (N,3) barycentric coordinates of the closest point in that triangle.
    """

    dist: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray


def signed_distance(points: np.ndarray, verts: np.ndarray, faces: np.ndarray,
                    max_dist: float = np.inf) -> SurfaceDistance:
    """Signed distance of (N,3) points to the mesh (verts (V,3), faces (T,3)); see module doc.

    Points farther than `max_dist` outside may get `dist = +inf` (normal 0) and are then never
    in contact.
    """
    points = np.asarray(points, np.float64)
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    from egophi.sim.physics.reference import reference_query

    q = reference_query(points, verts, faces, max_dist=max_dist)
    return SurfaceDistance(dist=np.asarray(q.dist, np.float64), normal=np.asarray(q.normal, np.float64),
                           triangle=np.asarray(q.face, np.int64), bary=np.asarray(q.bary, np.float64))


def proximity_frame(
    hand_verts: dict[str, np.ndarray],
    hand_faces: dict[str, np.ndarray],
    hand_valid: dict[str, bool],
    obj_verts: np.ndarray,
    obj_faces: np.ndarray,
    params: ProximityParams = ProximityParams(),
) -> dict[str, dict[str, np.ndarray]]:
    """Proximity prediction of one frame.

    Args:
      hand_verts: "left"/"right" -> (V_H,3) camera-frame vertices, m.
      hand_faces: "left"/"right" -> (T_H,3) faces.
      hand_valid: "left"/"right" -> whether the hand is present.
      obj_verts: (V_O,3) posed object vertices, m.
      obj_faces: (T_O,3) object faces.
      params: label parameters.

    Returns:
      mesh -> {"contact": (V,) float 0/1, "force": (V,3) N}.
    """
    obj_verts = np.asarray(obj_verts, np.float64)
    obj_faces = np.asarray(obj_faces, np.int64)
    out = {}
    obj_force = np.zeros_like(obj_verts)
    obj_contact = np.zeros(len(obj_verts), bool)
    for side in SIDES:
        verts = np.asarray(hand_verts[side], np.float64)
        if not hand_valid[side]:
            out[side] = {"contact": np.zeros(len(verts)), "force": np.zeros_like(verts)}
            continue
        q = signed_distance(verts, obj_verts, obj_faces, max_dist=params.zone)
        contact = q.dist < params.tau
        force = params.stiffness * np.maximum(0.0, params.zone - q.dist)[:, None] * q.normal * contact[:, None]
        out[side] = {"contact": contact.astype(np.float64), "force": force}
        # Newton's third law: -f at the closest point, spread over its triangle's vertices.
        tri = obj_faces[q.triangle[contact]]
        weights = q.bary[contact]
        for corner in range(3):
            np.add.at(obj_force, tri[:, corner], -force[contact] * weights[:, corner:corner + 1])
        back = signed_distance(obj_verts, verts, hand_faces[side], max_dist=params.zone)
        obj_contact |= back.dist < params.tau
    obj_contact |= np.linalg.norm(obj_force, axis=-1) > 0
    out["object"] = {"contact": obj_contact.astype(np.float64), "force": obj_force}
    return out


def constant_prediction(stats: DatasetStats, obj: str, batch_size: int,
                        num_verts: int) -> dict[str, dict[str, np.ndarray]]:
    """Mean predictor for a batch of object `obj` (`num_verts` vertices; an object unseen in
    training gets the mean of the train objects, see `DatasetStats.contact_freq`).

    Returns:
      mesh -> {"contact": (B,V) train contact frequency, "force_mag": (B,V) mean normalized
      magnitude}.
    """
    return {m: {"contact": np.tile(stats.contact_freq(m, obj, num_verts), (batch_size, 1)),
                "force_mag": np.tile(stats.force_mean(m, obj, num_verts), (batch_size, 1))} for m in MESHES}
