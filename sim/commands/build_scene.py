"""Hands + articulated object -> MJCF scene with soft contact (egophi.sim.scene.build).

Writes OUT/scene.xml (made with mujoco.MjSpec), OUT/pieces/*.obj (the CoACD convex pieces, one
mesh geom each), OUT/arrays.npz (piece -> true triangles, kept hand vertices, hand faces) and
OUT/manifest.json (which geom/body is which hand vertex and which object part/piece, parameters
with units, versions, input hashes, decomposition quality, culling counts). OUT is replaced
only once the new scene is complete. Convex decompositions are cached in
$EGOPHI_CACHE/coacd (default ~/.cache/egophi/coacd), so rebuilding is fast.

First it checks the mesh (egophi.sim.geometry.mesh_check) and prints one line: the problems found (open
edges, non-manifold or inconsistently oriented edges, overlapping shells, self-intersections)
and the sign rule chosen (pseudo-normal on closed consistent meshes, else the generalized
winding number); both are recorded in the manifest under "mesh_check".
"""

from __future__ import annotations

import argparse
import dataclasses
import logging

log = logging.getLogger("egophi.sim.build_scene")


# Option names that are not "--" + the field name with dashes (kept from the hand-written CLI);
# the other decomposition fields are "--coacd-<field>".
_FLAGS = {"threshold": "--coacd-threshold", "max_hull_verts": "--max-hull-verts",
          "preprocess_resolution": "--preprocess-resolution", "seed": "--seed"}
_NEGATED = {"cull": "--no-cull", "use_cache": "--no-cache"}  # default-True switches
_METAVARS = {"delta": "M", "tau": "M", "broad_pad": "M", "k": "N_PER_M", "stiffness": "S",
             "threshold": "T", "cache_dir": "DIR", "single_hull_below": "M", "max_miss": "M"}
_CHOICES = {"pair_mode": ("explicit", "contype"), "preprocess_mode": ("auto", "on", "off")}
# what the option means on this command line, beyond the field's own docstring
_EXTRA = {"delta": "each hand-vertex sphere has radius delta + --broad-pad",
          "k": "overrides --stiffness"}
_GROUPS = (("contact", "contact (ContactParams)"),
           ("decomposition", "convex decomposition (DecompositionSettings)"),
           (None, "scene (SceneConfig)"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", required=True, metavar="NAME|DIR|MESH",
                   help="built-in object name (egophi-sim info lists them), zoo:NAME (a generated "
                        "test mesh, egophi.sim.objects.zoo), an ARCTIC-layout template directory, "
                        "or a mesh file (.obj .stl .ply .glb .gltf .off) loaded as a rigid object "
                        "(an object.json beside it may give units, mass in kg, name)")
    p.add_argument("--units", choices=("m", "mm"), default=None,
                   help="units of a mesh file given to --object (default: its object.json's "
                        "'units', else m)")
    p.add_argument("--hands", default="builtin", metavar="builtin|MANO_DIR",
                   help="hand models when no --sequence is given: the built-in hand or a "
                        "directory with MANO_RIGHT.pkl / MANO_LEFT.pkl")
    p.add_argument("--sequence", default=None, metavar="SEQ.npz",
                   help="sequence file: hand vertex counts and faces come from it, and hand "
                        "vertices, pieces and hands that never come within the sphere radius of "
                        "each other in any valid frame are culled (none: keep everything)")
    p.add_argument("--out", required=True, metavar="DIR", help="scene directory to write")
    p.add_argument("--allow-open-mesh", action="store_true",
                   help="deprecated, no effect: open meshes, overlapping shells and "
                        "self-intersecting meshes are accepted; the mesh check prints what it "
                        "found and picks the winding-number sign rule for them")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    for group, title in _GROUPS:
        g = p.add_argument_group(title)
        for f, doc in _config_fields(group):
            _add_field(g, group, f, doc)


def _config_fields(group: str | None):
    """(field, docstring text) of SceneConfig (group None, nested dataclasses left out) or of
    its nested `contact` / `decomposition` dataclass."""
    from egophi.sim.scene.config import SceneConfig, field_docs

    cls = SceneConfig if group is None else type(getattr(SceneConfig(), group))
    docs = field_docs(cls)
    return [(f, docs.get(f.name, "")) for f in dataclasses.fields(cls)
            if group is not None or not dataclasses.is_dataclass(getattr(SceneConfig(), f.name))]


def _add_field(g, group: str | None, f: dataclasses.Field, doc: str) -> None:
    default = f.default_factory() if f.default is dataclasses.MISSING else f.default
    dest = _dest(group, f.name)
    text = "; ".join(t for t in (doc.rstrip("."), _EXTRA.get(f.name)) if t).replace("%", "%%")
    if f.name in _NEGATED:
        g.add_argument(_NEGATED[f.name], dest=dest, action="store_false", default=True,
                       help=f"turn off: {text}")
        return
    kind = str(f.type).split("|")[0].strip()
    flag = "--coacd-" + f.name.replace("_", "-") if group == "decomposition" else None
    flag = _FLAGS.get(f.name) or flag or "--" + f.name.replace("_", "-")
    if kind == "bool":
        g.add_argument(flag, dest=dest, action="store_true", default=default, help=text)
        return
    kw = dict(dest=dest, default=default, help=text, type={"int": int, "float": float}.get(kind, str),
              metavar=_METAVARS.get(f.name, {"int": "N", "float": "X"}.get(kind, "S")))
    if f.name in _CHOICES:
        kw.pop("metavar")
        kw["choices"] = _CHOICES[f.name]
    g.add_argument(flag, **kw)


def _dest(group: str | None, name: str) -> str:
    return name if group is None else f"{group}__{name}"


def config_from_args(args: argparse.Namespace):
    """The `SceneConfig` the parsed options describe."""
    from egophi.sim.physics.contact import ContactParams
    from egophi.sim.scene.config import SceneConfig
    from egophi.sim.scene.decompose import DecompositionSettings

    nested = {group: cls(**{f.name: getattr(args, _dest(group, f.name))
                            for f in dataclasses.fields(cls)})
              for group, cls in (("contact", ContactParams),
                                 ("decomposition", DecompositionSettings))}
    top = {f.name: getattr(args, f.name) for f, _ in _config_fields(None)}
    return SceneConfig(**nested, **top)


def _summary(scene) -> str:
    from egophi.sim.formats.sequence import SIDES

    m = scene.manifest
    dec, cull = m["decomposition"], m["culling"]
    rows = [("part", "pieces", "true->hull mm", "hull->true mm", "volume ratio", "cached")]
    for part in dec["parts"]:
        rows.append((str(part["part"]), str(part["num_pieces"]),
                     f"{part['hausdorff_true_to_hulls_mm']:.2f}",
                     f"{part['hausdorff_hulls_to_true_mm']:.2f}",
                     f"{part['volume_ratio']:.3f}", "yes" if part["cache_hit"] else "no"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    spheres = ", ".join(f"{s} {cull['vertices_kept'][s]}/{cull['vertices_total'][s]}"
                        for s in SIDES)
    lines += [
        f"object {m['object_name']}: {m['object']['num_parts']} part(s), pieces kept "
        f"{cull['pieces_kept']}/{cull['pieces_total']}",
        f"spheres kept: {spheres} (delta {m['params']['delta_m']} m, sphere radius "
        f"{m['params']['sphere_radius_m']:.4g} m, k "
        f"{m['params']['k_N_per_m']:g} N/m){'' if cull['enabled'] else ', no culling'}",
        f"cache hits {dec['cache_hits']}/{dec['cache_hits'] + dec['cache_misses']}, "
        f"built in {m['build_seconds']:.1f} s -> {scene.root}",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from egophi.sim.geometry.mesh_check import analyze_object
    from egophi.sim.objects.load import load_object
    from egophi.sim.scene.build import build_scene

    config = config_from_args(args).validate()
    sequence = None
    if args.sequence is not None:
        from egophi.sim.formats.sequence import read_sequence

        sequence = read_sequence(args.sequence)
    if args.allow_open_mesh:
        log.warning("--allow-open-mesh is deprecated and has no effect: open meshes are "
                    "accepted (winding-number sign rule)")
    obj = load_object(args.object, units=args.units)
    print(analyze_object(obj).line(), flush=True)
    scene = build_scene(obj, args.out, hands=args.hands, sequence=sequence, config=config,
                        progress=not args.no_progress)
    print(_summary(scene))
    return 0
