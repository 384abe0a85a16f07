"""What every labelling backend reads off a scene: its object, the hinge's qpos, ring tables.

No JAX and no MuJoCo import here, so the host labellers (the bench's C MuJoCo peer) load
without JAX.
"""

from __future__ import annotations

import numpy as np

CANDIDATES = ("grid", "knn")  # exact triangle grid (default); knn: approximate fast mode


def scene_object(scene):
    """The `ArticulatedObject` a scene was built for."""
    obj = getattr(scene, "object", None)
    if obj is not None:
        return obj
    from egophi.sim.objects.load import load_object

    m = scene.manifest
    spec = m.get("object_source") or m.get("object_name") or m.get("object")
    if isinstance(spec, dict):
        spec = spec.get("source") or spec.get("name")
    if isinstance(spec, str) and spec.startswith("builtin:"):
        spec = spec.removeprefix("builtin:")
    return load_object(spec)


def hinge_qpos(scene) -> tuple[np.ndarray, np.ndarray]:
    """(qpos0, dqpos/darti) with the object at its template pose; checks linearity in arti."""
    z3 = np.zeros((1, 3))
    q = [np.asarray(scene.qpos_for(np.array([a]), z3, z3), np.float64)[0] for a in (0.0, 0.5, 1.0)]
    dq = q[2] - q[0]
    if not np.allclose(q[1], q[0] + 0.5 * dq, atol=1e-9):
        raise ValueError("scene.qpos_for is not linear in the articulation angle")
    return q[0], dq


def ring_table(faces: np.ndarray, verts: np.ndarray, num_verts: int) -> np.ndarray:
    """(len(verts), R) faces incident to each vertex in `verts`, -1 padded."""
    inc: list[list[int]] = [[] for _ in range(num_verts)]
    for t, f in enumerate(faces):
        for v in f:
            inc[int(v)].append(t)
    R = max([len(inc[int(v)]) for v in verts] + [1])
    out = np.full((len(verts), R), -1, np.int32)
    for i, v in enumerate(verts):
        out[i, :len(inc[int(v)])] = inc[int(v)]
    return out
