"""Per-vertex colours and force arrows of one frame: pure numpy, no viewer.

Colour modes (each with a colour bar whose range and unit are `ColorScale`):
- "contact": the mesh's base colour, contact red where the contact value (a bool label or a
  predicted probability) exceeds the threshold;
- "force": force magnitude in N on a perceptual map (plasma), grey where there is no force;
- "distance": signed distance in mm on a diverging map (blue inside, red outside, white at
  the surface), clipped to ±δ; grey where the label has none (out of the zone, or the object).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONTACT_RGB = (217, 26, 26)          # in contact (same red as `egophi-sim show`)
NO_VALUE_RGB = (200, 200, 200)       # no force / no distance
BASE_RGB = {"left": (140, 178, 230), "right": (242, 191, 140), "object": (190, 190, 190)}
MODES = ("contact", "force", "distance")

# Arrow colours: hand forces, object reactions, equilibrium normal / tangential, support.
ARROW_RGB = {"hand": (255, 140, 0), "object": (0, 150, 255), "eq_normal": (120, 60, 200),
             "eq_tangent": (0, 170, 150), "support": (90, 90, 90)}


@dataclass(frozen=True)
class ColorScale:
    """What a colour means: `mode`, range [lo, hi] in `unit`, and the label of the bar."""

    mode: str
    lo: float
    hi: float
    unit: str
    label: str


def _plasma(t: np.ndarray) -> np.ndarray:
    """matplotlib's plasma map at t in [0, 1], (N,3) uint8 (a 9-stop table, linear between)."""
    stops = np.array([[13, 8, 135], [84, 2, 163], [139, 10, 165], [185, 50, 137], [219, 92, 104],
                      [244, 136, 73], [254, 188, 43], [240, 249, 33], [240, 249, 33]], float)
    x = np.clip(np.asarray(t, float), 0.0, 1.0) * 7.0
    i = np.minimum(np.floor(x).astype(int), 7)
    w = (x - i)[..., None]
    return np.round(stops[i] * (1 - w) + stops[i + 1] * w).astype(np.uint8)


def _diverging(t: np.ndarray) -> np.ndarray:
    """Blue (t = -1) - white (0) - red (+1), (N,3) uint8."""
    t = np.clip(np.asarray(t, float), -1.0, 1.0)[..., None]
    blue, white, red = np.array([40, 80, 200.0]), np.array([245, 245, 245.0]), np.array([200, 40, 40.0])
    rgb = np.where(t < 0, white + (blue - white) * (-t), white + (red - white) * t)
    return np.round(rgb).astype(np.uint8)


def force_scale(max_force: float) -> ColorScale:
    top = float(max_force) if max_force > 0 else 1.0
    return ColorScale("force", 0.0, top, "N", "force magnitude [N]")


def distance_scale(delta: float) -> ColorScale:
    d = 1000.0 * float(delta)
    return ColorScale("distance", -d, d, "mm", "signed distance [mm] (negative inside)")


def contact_scale(threshold: float = 0.5) -> ColorScale:
    return ColorScale("contact", 0.0, 1.0, "", f"contact (red: value > {threshold:g})")


def vertex_colors(mode: str, name: str, num_verts: int, *, contact=None, force=None, dist=None,
                  scale: ColorScale, threshold: float = 0.5) -> np.ndarray:
    """(V,3) uint8 colours of one mesh.

    Args:
      mode: one of `MODES`.
      name: "left", "right", "object" (picks the base colour; unknown names get the object's).
      num_verts: V.
      contact: (V,) bool or probability, or None (no contact shown).
      force: (V,3) N or (V,) magnitude, or None.
      dist: (V,) signed distance in m (+inf out of the zone), or None.
      scale: range of the force / distance map (`force_scale`, `distance_scale`).
      threshold: contact value above which a vertex is in contact.
    """
    base = np.asarray(BASE_RGB.get(name, BASE_RGB["object"]), np.uint8)
    out = np.tile(base, (num_verts, 1))
    if mode == "contact":
        if contact is not None:
            out[np.asarray(contact, float) > threshold] = CONTACT_RGB
        return out
    if mode == "force":
        if force is None:
            return out
        f = np.asarray(force, float)
        mag = np.linalg.norm(f, axis=-1) if f.ndim == 2 else f
        out[:] = NO_VALUE_RGB
        loaded = mag > 0
        out[loaded] = _plasma(mag[loaded] / max(scale.hi, 1e-12))
        return out
    if mode == "distance":
        if dist is None:
            return out
        d = 1000.0 * np.asarray(dist, float)
        out[:] = NO_VALUE_RGB
        ok = np.isfinite(d)
        out[ok] = _diverging(d[ok] / max(scale.hi, 1e-12))
        return out
    raise ValueError(f"unknown colour mode {mode!r} (have {', '.join(MODES)})")


def colorbar_rgb(scale: ColorScale, width: int = 256, height: int = 14) -> np.ndarray:
    """(height, width, 3) uint8 picture of the colour map of `scale`, low values on the left."""
    t = np.linspace(0.0, 1.0, width)
    if scale.mode == "force":
        row = _plasma(t)
    elif scale.mode == "distance":
        row = _diverging(2 * t - 1)
    else:
        row = np.where((t > 0.5)[:, None], np.asarray(CONTACT_RGB, np.uint8),
                       np.asarray(BASE_RGB["object"], np.uint8))
    return np.repeat(row[None], height, axis=0).astype(np.uint8)


def arrow_segments(points: np.ndarray, vectors: np.ndarray, metres_per_newton: float,
                   min_newton: float = 1e-6) -> np.ndarray:
    """(N,2,3) start/end points of the arrows of the non-zero `vectors` (N) at `points` (m):
    an arrow of |f| newtons is |f| * metres_per_newton metres long."""
    p, v = np.asarray(points, float), np.asarray(vectors, float)
    keep = np.linalg.norm(v, axis=-1) > min_newton
    p, v = p[keep], v[keep]
    return np.stack([p, p + v * metres_per_newton], axis=1).astype(np.float32)


def split_normal_tangent(force: np.ndarray, normal_dir: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normal part, tangential part) of forces (V,3) along unit-or-zero directions (V,3)."""
    f, n = np.asarray(force, float), np.asarray(normal_dir, float)
    fn = np.sum(f * n, axis=-1, keepdims=True) * n
    return fn, f - fn


def unit_directions(force: np.ndarray) -> np.ndarray:
    """Unit vectors along forces (V,3); zero where the force is zero."""
    f = np.asarray(force, float)
    mag = np.linalg.norm(f, axis=-1, keepdims=True)
    return np.where(mag > 0, f / np.maximum(mag, 1e-300), 0.0)


def arrows_of(frame_meshes: dict, forces: str) -> dict[str, tuple]:
    """kind -> (points (N,3), vectors (N,3) N) of the arrows a frame can draw.

    Kinds: "hand" (forces on hand vertices), "object" (reactions on object vertices) with
    `forces="penalty"`; "eq_normal", "eq_tangent" (the equilibrium forces split along the
    penalty direction) and "support" with `forces="equilibrium"`.
    """
    out: dict[str, tuple] = {}

    def add(kind, p, v):
        if p is None or v is None or not len(p):
            return
        prev = out.get(kind)
        out[kind] = (p, v) if prev is None else (np.concatenate([prev[0], p]), np.concatenate([prev[1], v]))

    for name, m in frame_meshes.items():
        if forces == "penalty" and m.force is not None:
            add("object" if name == "object" else "hand", m.verts, m.force)
        elif forces == "equilibrium" and m.force_eq is not None:
            if name == "object":
                add("support", m.verts, m.force_eq)
            elif m.normal is not None:
                fn, ft = split_normal_tangent(m.force_eq, m.normal)
                add("eq_normal", m.verts, fn)
                add("eq_tangent", m.verts, ft)
    return out
