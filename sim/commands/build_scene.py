"""Hands + articulated object -> MJCF scene with soft contact (egophi.sim.scene).

Writes OUT/scene.xml (made with mujoco.MjSpec), OUT/pieces/*.obj (the CoACD convex pieces, one
mesh geom each), OUT/arrays.npz (piece -> true triangles, kept hand vertices, hand faces) and
OUT/manifest.json (which geom/body is which hand vertex and which object part/piece, parameters
with units, versions, input hashes, decomposition quality, culling counts). OUT is replaced
only once the new scene is complete. Convex decompositions are cached in
$EGOPHI_CACHE/coacd (default ~/.cache/egophi/coacd), so rebuilding is fast.

First it checks the mesh (egophi.sim.mesh_check) and prints one line: the problems found (open
edges, non-manifold or inconsistently oriented edges, overlapping shells, self-intersections)
and the sign rule chosen (pseudo-normal on closed consistent meshes, else the generalized
winding number); both are recorded in the manifest under "mesh_check".
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger("egophi.sim.build_scene")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", required=True, metavar="NAME|DIR|MESH",
                   help="built-in object name (egophi-sim info lists them), zoo:NAME (a generated "
                        "test mesh, egophi.sim.mesh_zoo), an ARCTIC-layout template directory, "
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
                        "vertices, pieces and hands that never come within --delta of each "
                        "other in any valid frame are culled (none: keep everything)")
    p.add_argument("--out", required=True, metavar="DIR", help="scene directory to write")
    p.add_argument("--delta", type=float, default=0.02, metavar="M",
                   help="contact distance delta, m (default 0.02); each hand-vertex sphere "
                        "has radius delta + --broad-pad")
    p.add_argument("--broad-pad", type=float, default=None, metavar="M",
                   help="broad-phase padding of the spheres, m, in [0, delta]: catches vertices "
                        "near true material the convex hulls miss; labels still use delta "
                        "(default: automatic = the largest measured true->hull miss of the "
                        "object's parts rounded up to 0.5 mm, at least 0.5 mm)")
    p.add_argument("--pair-mode", choices=("explicit", "contype"), default="explicit",
                   help="how sphere-piece collision pairs are declared: one explicit <pair> "
                        "each (MJX put_model linear in the pairs) or contype/conaffinity "
                        "filtering (MJX put_model quadratic in the body count; ~30 s for "
                        "2x634 spheres); same contacts (default: explicit)")
    p.add_argument("--stiffness", type=float, default=10.0, metavar="S",
                   help="SOFA contactStiffness of each body; k = S^2 / delta, N/m")
    p.add_argument("--k", type=float, default=None, metavar="N_PER_M",
                   help="penalty spring constant k, N/m (overrides --stiffness; none: "
                        "stiffness^2 / delta = 5000)")
    p.add_argument("--tau", type=float, default=0.0025, metavar="M",
                   help="contact-mask threshold on the signed distance, m (stored for label)")
    p.add_argument("--coacd-threshold", type=float, default=0.05, metavar="T",
                   help="CoACD concavity threshold in (0, 1]; lower = more, tighter pieces")
    p.add_argument("--max-hull-verts", type=int, default=64, metavar="N",
                   help="most vertices per convex piece (MJX: keep <= 64)")
    p.add_argument("--preprocess-resolution", type=int, default=50, metavar="N",
                   help="CoACD manifold pre-processing voxel resolution (used on non-manifold "
                        "parts only)")
    p.add_argument("--seed", type=int, default=0, help="CoACD random seed")
    p.add_argument("--max-pairs", type=int, default=None, metavar="N",
                   help="MJX custom numeric max_geom_pairs: at most N sphere-piece pairs per "
                        "piece mesh are collided, nearest bounding spheres first (none: no cap; "
                        "a cap below the true number of touching pairs drops contacts)")
    p.add_argument("--max-contacts", type=int, default=None, metavar="N",
                   help="MJX custom numeric max_contact_points: keep the N deepest contacts "
                        "(none: no cap)")
    p.add_argument("--no-cull", action="store_true",
                   help="keep every hand vertex and piece even with --sequence")
    p.add_argument("--allow-open-mesh", action="store_true",
                   help="deprecated, no effect: open meshes, overlapping shells and "
                        "self-intersecting meshes are accepted; the mesh check prints what it "
                        "found and picks the winding-number sign rule for them")
    p.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="decomposition cache (none: $EGOPHI_CACHE/coacd, else "
                        "~/.cache/egophi/coacd)")
    p.add_argument("--no-cache", action="store_true",
                   help="neither read nor write the decomposition cache")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _summary(scene) -> str:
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
                        for s in ("left", "right"))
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
    from egophi.sim.contact import ContactParams
    from egophi.sim.decompose import DecompositionSettings
    from egophi.sim.mesh_check import analyze_object
    from egophi.sim.objects import load_object
    from egophi.sim.scene import build_scene

    params = ContactParams(stiffness=args.stiffness, delta=args.delta, tau=args.tau, k=args.k)
    settings = DecompositionSettings(threshold=args.coacd_threshold,
                                     max_hull_verts=args.max_hull_verts,
                                     preprocess_resolution=args.preprocess_resolution,
                                     seed=args.seed)
    sequence = None
    if args.sequence is not None:
        from egophi.sim.sequence import read_sequence

        sequence = read_sequence(args.sequence)
    if args.allow_open_mesh:
        log.warning("--allow-open-mesh is deprecated and has no effect: open meshes are "
                    "accepted (winding-number sign rule)")
    obj = load_object(args.object, units=args.units)
    print(analyze_object(obj).line(), flush=True)
    scene = build_scene(obj, args.out, hands=args.hands, sequence=sequence,
                        params=params, decomposition=settings, cull=not args.no_cull,
                        max_pairs=args.max_pairs, max_contacts=args.max_contacts,
                        cache_dir=args.cache_dir, use_cache=not args.no_cache,
                        progress=not args.no_progress, broad_pad=args.broad_pad,
                        pair_mode=args.pair_mode)
    print(_summary(scene))
    return 0
