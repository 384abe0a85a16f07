"""The built-in objects (`assets/objects/`): their procedural parts, and the template writer.

Each built-in is a `BuiltinSpec` of closed parts made with `egophi.sim.geometry.shapes`.
`python -m egophi.sim.objects.builtin [--out DIR] [NAME ...]` (re)writes the built-in templates
in the ARCTIC layout (`mesh.obj`, `parts.json`, `object.json`; see `egophi.sim.objects.load`).
Object frame of every built-in: metres, z up, the closed object resting on the z = 0 plane and
centred in x and y (scissors: centred on the pivot). Positive articulation opens the object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egophi.sim.core.fileio import atomic_dir
from egophi.sim.geometry.shapes import (
    GAP,
    arc,
    capped_cylinder,
    extrude,
    line,
    mesh_outline,
    mesh_stats,
    revolve,
    rounded_box,
    sdf_ellipse_ring,
    sdf_polygon,
    sdf_segment,
    smooth,
)
from egophi.sim.objects.load import builtin_objects_dir


@dataclass(frozen=True)
class BuiltinSpec:
    """A generated built-in object.

    Attributes:
      name: template name (directory under assets/objects/).
      description: one line.
      parts: list of (verts (V_p,3) m, faces (T_p,3)) closed meshes; the list index is the raw
        part id written to parts.json.
      mass: kg, whole object.
      moving_part: raw id of the part that rotates, or None (rigid).
      axis: (3,) unit hinge axis; positive articulation opens the object.
      pivot: (3,) point on the hinge, m.
      arti_range: (2,) radians.
      nominal_volume: m^3, analytic volume of the nominal dimensions (checked by the tests).
      nominal_size: (3,) m, nominal bounding box extents.
    """

    name: str
    description: str
    parts: list
    mass: float
    moving_part: int | None
    axis: tuple[float, float, float]
    pivot: tuple[float, float, float]
    arti_range: tuple[float, float]
    nominal_volume: float
    nominal_size: tuple[float, float, float]
    extra: dict = field(default_factory=dict)


def _hinged_slabs(name, description, base_size, base_r, top_size, top_r, max_edge, mass,
                  arti_max, volume) -> BuiltinSpec:
    """Base slab with a lid/screen/cover slab above it, hinged along the back (-y) top edge."""
    bx, by, bz = base_size
    tx, ty, tz = top_size
    base = rounded_box(base_size, base_r, max_edge, (0, 0, bz / 2))
    z_top = bz + GAP
    top = rounded_box(top_size, top_r, max_edge, (0, -by / 2 + ty / 2, z_top + tz / 2))
    # Lid points have y >= -by/2 and z >= bz: rotating about +x through the back edge lifts
    # the front edge (positive arti opens).
    return BuiltinSpec(name, description, [base, top], mass, 1, (1.0, 0.0, 0.0),
                       (0.0, -by / 2, bz + GAP / 2), (0.0, arti_max), volume,
                       (max(bx, tx), max(by, ty), bz + GAP + tz))


def make_box_lid() -> BuiltinSpec:
    size, lid = (0.12, 0.09, 0.058), (0.12, 0.09, 0.012)
    return _hinged_slabs("box_lid", "box 12 x 9 x 7 cm with a lid hinged at the back top edge",
                         size, 0.004, lid, 0.003, 0.008, 0.25, 1.8,
                         0.12 * 0.09 * 0.07)


def make_laptop() -> BuiltinSpec:
    return _hinged_slabs("laptop", "laptop: 30 x 21 x 1.8 cm base, 5 mm screen hinged at the back",
                         (0.30, 0.21, 0.018), 0.005, (0.30, 0.21, 0.005), 0.002, 0.0105, 1.6,
                         2.3, 0.30 * 0.21 * 0.023)


def make_notebook() -> BuiltinSpec:
    # Laid out with the spine along x at the back (-y) edge: the same hinge as a lid; it opens
    # flat at arti = pi.
    return _hinged_slabs("notebook", "notebook 21 x 15 cm of two 8 mm halves hinged at the spine",
                         (0.21, 0.15, 0.008), 0.002, (0.21, 0.15, 0.008), 0.002, 0.01, 0.45,
                         math.pi, 0.21 * 0.15 * 0.016)


def make_waffle_iron() -> BuiltinSpec:
    radius, half, fillet = 0.10, 0.04, 0.012
    bottom = capped_cylinder(radius, half, fillet, 0.0095)
    top = capped_cylinder(radius, half, fillet, 0.0095, z0=half + GAP)
    nominal = 2 * (math.pi * radius**2 * half - (2 * math.pi * radius) * (1 - math.pi / 4) * fillet**2 * 2)
    return BuiltinSpec("waffle_iron", "round clamshell waffle iron, two 4 cm halves, 20 cm across",
                       [bottom, top], 2.2, 1, (1.0, 0.0, 0.0), (0.0, -radius, half + GAP / 2),
                       (0.0, 1.75), nominal, (2 * radius, 2 * radius, 2 * half + GAP))


def make_bottle() -> BuiltinSpec:
    radius, neck_r, cap_r, height = 0.035, 0.014, 0.015, 0.20
    z_sh0, z_sh1, z_neck = 0.135, 0.165, 0.178
    e = 0.005
    body = revolve([line((0, 0), (radius - 0.006, 0)),
                    arc((radius - 0.006, 0.006), 0.006, -math.pi / 2, 0),
                    line((radius, 0.006), (radius, z_sh0)),
                    smooth((radius, z_sh0), (neck_r, z_sh1)),
                    line((neck_r, z_sh1), (neck_r, z_neck - 0.0015)),
                    arc((neck_r - 0.0015, z_neck - 0.0015), 0.0015, 0, math.pi / 2),
                    line((neck_r - 0.0015, z_neck), (0, z_neck))], e)
    z_cap = z_neck + GAP
    cap = capped_cylinder(cap_r, height - z_cap, 0.0015, e, z0=z_cap, top_fillet=0.004)
    shoulder = math.pi * (z_sh1 - z_sh0) * (radius**2 + neck_r**2) / 2  # cosine blend, ~mean r^2
    nominal = (math.pi * radius**2 * z_sh0 + shoulder + math.pi * neck_r**2 * (z_neck - z_sh1)
               + math.pi * cap_r**2 * (height - z_cap))
    # Cap hinged at its back (-y) bottom rim: rotating about +x lifts the front of the cap.
    return BuiltinSpec("bottle", "bottle 7 cm across, 20 cm tall, flip cap hinged at the rim",
                       [body, cap], 0.55, 1, (1.0, 0.0, 0.0), (0.0, -cap_r, z_neck + GAP / 2),
                       (0.0, 1.9), nominal, (2 * radius, 2 * radius, height))


def _scissor_half_sdf(x, y):
    """Outline of one scissor half (blade to +x, finger ring at -x, -y side), m."""
    blade = sdf_polygon(x, y, [(-0.004, -0.009), (0.02, -0.0085), (0.07, -0.0045), (0.089, -0.0012),
                               (0.09, 0.0), (0.088, 0.0012), (0.05, 0.004), (0.0, 0.006),
                               (-0.004, 0.005)]) - 0.0005
    hub = np.hypot(x, y) - 0.009
    shank = sdf_segment(x, y, (0.0, -0.002), (-0.045, -0.016), 0.0042)
    ring = sdf_ellipse_ring(x, y, (-0.062, -0.02), (0.019, 0.014), 0.0048)
    return np.minimum(np.minimum(blade, hub), np.minimum(shank, ring))


def make_scissors() -> BuiltinSpec:
    thick, h = 0.0025, 0.003
    pts, tris, loops = mesh_outline(_scissor_half_sdf, (-0.085, -0.038, 0.095, 0.012), h)
    lower = extrude(pts, tris, loops, 0.0, thick, h)
    mirrored = pts * np.array([1.0, -1.0])
    upper = extrude(mirrored, tris[:, ::-1], [lp[::-1] for lp in loops], thick + GAP,
                    2 * thick + GAP, h)
    e1, e2 = pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]]
    area = float(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() / 2)
    # The upper half's ring sits at +y: opening spreads the rings, i.e. the upper half turns
    # clockwise seen from above (about -z), sending its blade tip to -y.
    return BuiltinSpec("scissors", "scissors 17 cm long, two 2.5 mm halves on a central pivot",
                       [lower, upper], 0.08, 1, (0.0, 0.0, -1.0), (0.0, 0.0, thick + GAP / 2),
                       (0.0, 1.0), 2 * area * thick, (0.17, 0.07, 2 * thick + GAP),
                       extra={"outline_area_m2": area})


def make_cube() -> BuiltinSpec:
    cube = rounded_box((0.08, 0.08, 0.08), 0.003, 0.0105, (0, 0, 0.04))
    return BuiltinSpec("cube", "rigid 8 cm cube with 3 mm rounded edges", [cube], 0.3, None,
                       (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0), 0.08**3, (0.08, 0.08, 0.08))


def make_cylinder() -> BuiltinSpec:
    can = capped_cylinder(0.035, 0.12, 0.002, 0.009)
    return BuiltinSpec("cylinder", "rigid cylinder (can) 7 cm across, 12 cm tall", [can], 0.35,
                       None, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0),
                       math.pi * 0.035**2 * 0.12, (0.07, 0.07, 0.12))


BUILDERS: dict[str, Callable[[], BuiltinSpec]] = {
    "box_lid": make_box_lid,
    "laptop": make_laptop,
    "waffle_iron": make_waffle_iron,
    "scissors": make_scissors,
    "bottle": make_bottle,
    "notebook": make_notebook,
    "cube": make_cube,
    "cylinder": make_cylinder,
}


def merge_parts(parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate part meshes into one: verts (V,3), faces (T,3), raw part id per vertex (V,)."""
    verts, faces, ids, offset = [], [], [], 0
    for k, (v, f) in enumerate(parts):
        verts.append(v)
        faces.append(f + offset)
        ids.append(np.full(len(v), k, np.int64))
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(ids)


def write_template(directory: str | Path, spec: BuiltinSpec) -> None:
    """Write `spec` as an ARCTIC-layout template directory (atomically), units metres."""
    verts, faces, ids = merge_parts(spec.parts)
    with atomic_dir(directory) as tmp:
        tmp.chmod(0o755)  # mkdtemp makes it private; templates are package data
        with open(tmp / "mesh.obj", "w") as f:
            f.write(f"# egophi built-in object '{spec.name}': {spec.description}\n# units: m\n")
            f.write("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts))
            f.write("".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
        (tmp / "parts.json").write_text(json.dumps(ids.tolist()) + "\n")
        meta = {"units": "m", "mass": spec.mass, "moving_part": spec.moving_part,
                "axis": list(spec.axis), "pivot": [round(p, 7) for p in spec.pivot],
                "arti_range": list(spec.arti_range), "description": spec.description,
                "nominal_volume": float(f"{spec.nominal_volume:.6g}"),
                "nominal_size": [round(x, 6) for x in spec.nominal_size],
                "generator": "egophi.sim.objects.builtin"}
        (tmp / "object.json").write_text(json.dumps(meta, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Command line: regenerate the built-in object templates."""
    from tqdm import tqdm

    parser = argparse.ArgumentParser(prog="python -m egophi.sim.objects.builtin", description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"objects to write (default: all of {', '.join(BUILDERS)})")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: the installed egophi/assets/objects)")
    args = parser.parse_args(argv)
    unknown = [n for n in args.names if n not in BUILDERS]
    if unknown:
        parser.error(f"unknown object(s) {', '.join(unknown)}; choose from {', '.join(BUILDERS)}")
    out = args.out or builtin_objects_dir()
    for name in tqdm(args.names or list(BUILDERS), desc="objects", unit="obj"):
        spec = BUILDERS[name]()
        for k, (v, f) in enumerate(spec.parts):
            s = mesh_stats(v, f)
            if not (s["watertight"] and s["winding_consistent"] and s["volume"] > 0):
                raise RuntimeError(f"{name} part {k} is not a closed outward mesh: {s}")
        write_template(out / name, spec)
        n = sum(len(v) for v, _ in spec.parts)
        tqdm.write(f"{name}: {n} vertices, {sum(len(f) for _, f in spec.parts)} faces")
    return 0


if __name__ == "__main__":
    sys.exit(main())
