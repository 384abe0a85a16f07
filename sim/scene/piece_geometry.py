"""Geometry of a part's convex pieces in a scene: faces near a hull, inertia, broad-phase pad.

Pure numpy (trimesh for the mass properties), no I/O.
"""

from __future__ import annotations

import numpy as np

from egophi.sim.scene.convex_hull import signed_volume

# The automatic broad-phase pad of a scene is a multiple of this, at least one step (m).
PAD_STEP = 5e-4


def triangles_near_hull(verts: np.ndarray, faces: np.ndarray, equations: np.ndarray,
                        distance: float, slack: float = 1e-6) -> np.ndarray:
    """Indices of the faces whose distance to a convex hull may be <= `distance`.

    Uses the bound `dist(tri, hull) >= max_k min_{v in tri} (n_k . v + b_k)`: a face is dropped
    only when one facet plane separates all its vertices from the hull by more than `distance`.

    Args:
      verts: (V, 3) vertices; faces: (T, 3) triangles; equations: (K, 4) hull facet planes.
      distance: m.
      slack: added to `distance` (m), for float32 copies of the hull.

    Returns:
      (T_near,) int64 face indices.
    """
    tri = verts[faces]  # (T, 3, 3)
    heights = np.einsum("tvi,ki->tvk", tri, equations[:, :3]) + equations[:, 3]
    bound = heights.min(1).max(1)
    return np.flatnonzero(bound <= distance + slack)


def mass_properties(verts: np.ndarray, faces: np.ndarray, mass: float):
    """(com (3,), inertia about com (3,3)) of a closed mesh of uniform density and `mass`."""
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=False)
    volume = float(mesh.volume)
    if not abs(volume) > 1e-15:
        mesh = mesh.convex_hull
        volume = float(mesh.volume)
    mesh.density = mass / abs(volume)
    inertia = np.asarray(mesh.moment_inertia, np.float64) * np.sign(volume)
    return np.asarray(mesh.center_mass, np.float64), inertia


def part_inertials(parts: list[tuple[np.ndarray, np.ndarray]], mass: float) -> list[dict]:
    """Mass (total split by true part volume), COM and full inertia of each closed part.

    Args:
      parts: (verts (V, 3), faces (T, 3)) of each part, template frame, metres.
      mass: total mass, kg.

    Returns:
      Per part a dict: `mass` kg, `com` [3] m, `fullinertia` [Ixx, Iyy, Izz, Ixy, Ixz, Iyz]
      kg m² about the COM (MuJoCo's order).
    """
    volumes = np.array([abs(signed_volume(v, f)) for v, f in parts])
    out = []
    for (verts, faces), vol in zip(parts, volumes):
        m_part = mass * vol / volumes.sum()
        com, inertia = mass_properties(verts, faces, m_part)
        out.append(dict(mass=m_part, com=com.tolist(),
                        fullinertia=[inertia[0, 0], inertia[1, 1], inertia[2, 2],
                                     inertia[0, 1], inertia[0, 2], inertia[1, 2]]))
    return out


def auto_broad_pad(misses_mm, step: float = PAD_STEP) -> float:
    """Automatic broad-phase padding from the parts' measured true->hull misses.

    CoACD hulls can miss true material (`DecompositionQuality.hausdorff_true_to_hulls_mm`), so
    a vertex within delta of the true surface may lie farther than delta from every hull. The
    pad is the largest miss rounded up to `step`, at least `step` (the miss is sampled, so it
    can underestimate the true maximum by a little).

    Args:
      misses_mm: per-part true->hull Hausdorff distances, mm.
      step: rounding step and minimum, m.

    Returns:
      Pad in metres.
    """
    worst = max([0.0, *(float(m) * 1e-3 for m in misses_mm)])
    # a 1e-9 tolerance keeps an exact multiple (1.0 mm) from rounding up to the next step
    return float(step * max(1, int(np.ceil(worst / step - 1e-9))))
