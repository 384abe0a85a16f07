"""Build the built-in hands and objects and print (and optionally save) a summary.

A quick check that the installation works: every built-in asset loads, poses and is a closed
surface. With --object/--hands it summarizes one template directory or MANO directory instead.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", action="append", default=None, metavar="NAME|DIR|MESH",
                   help="object(s) to summarize: built-in name, zoo:NAME, template directory, or "
                        "a rigid mesh file (.obj .stl .ply .glb .gltf .off; MESH#units=mm for "
                        "millimetres) (default: every built-in object)")
    p.add_argument("--hands", default="builtin", metavar="builtin|MANO_DIR",
                   help="hand model: the built-in procedural hand or a directory with MANO_*.pkl")
    p.add_argument("--out", default=None, metavar="JSON", help="also write the summary as JSON")


def summarize(objects: list[str] | None, hands: str) -> dict:
    """Load, pose and measure the requested hands and objects."""
    import numpy as np
    import trimesh

    from egophi.sim.formats.sequence import SIDES
    from egophi.sim.hands.load import load_hand
    from egophi.sim.objects.load import list_builtin_objects, load_object

    out: dict = {"hands": {}, "objects": {}}
    for side in SIDES:
        h = load_hand(hands, side=side)
        o = h.forward(np.zeros((1, 3)), np.zeros((1, h.hands_components.shape[1] if h.use_pca else 45)))
        m = trimesh.Trimesh(o.vertices[0], h.faces, process=False)
        ext = o.vertices[0].max(0) - o.vertices[0].min(0)
        out["hands"][side] = {"name": h.name, "verts": int(h.v_template.shape[0]),
                              "faces": int(h.faces.shape[0]), "watertight": bool(m.is_watertight),
                              "extent_cm": [round(float(x) * 100, 1) for x in ext]}
    for name in objects or list_builtin_objects():
        obj = load_object(name)
        lo, hi = obj.arti_range
        v = obj.pose(np.array([0.5 * (lo + hi)]), np.zeros((1, 3)), np.zeros((1, 3)))[0]
        ext = v.max(0) - v.min(0)
        closed = all(trimesh.Trimesh(obj.verts, obj.faces[obj.face_parts == p], process=True).is_watertight
                     for p in range(obj.num_parts))
        vol = sum(trimesh.Trimesh(obj.verts, obj.faces[obj.face_parts == p]).volume
                  for p in range(obj.num_parts))
        out["objects"][obj.name] = {"verts": int(obj.verts.shape[0]), "faces": int(obj.faces.shape[0]),
                                    "parts": int(obj.num_parts), "watertight": bool(closed),
                                    "volume_cm3": round(float(vol) * 1e6, 1), "mass_kg": float(obj.mass),
                                    "extent_cm": [round(float(x) * 100, 1) for x in ext],
                                    "arti_range_rad": [float(lo), float(hi)]}
    return out


def run(args: argparse.Namespace) -> int:
    from egophi.sim.core.fileio import save_json

    s = summarize(args.object, args.hands)
    print(f"{'hand':<8}{'model':<12}{'verts':>7}{'faces':>7}  watertight  extent (cm)")
    for side, h in s["hands"].items():
        print(f"{side:<8}{h['name']:<12}{h['verts']:>7}{h['faces']:>7}  {str(h['watertight']):<10}  {h['extent_cm']}")
    print(f"\n{'object':<14}{'verts':>7}{'faces':>7}{'parts':>6}  watertight{'vol cm3':>10}{'kg':>7}  extent (cm, half open)")
    for name, o in s["objects"].items():
        print(f"{name:<14}{o['verts']:>7}{o['faces']:>7}{o['parts']:>6}  {str(o['watertight']):<10}"
              f"{o['volume_cm3']:>10}{o['mass_kg']:>7.2f}  {o['extent_cm']}")
    if args.out:
        save_json(args.out, s)
        print(f"\nwrote {args.out}")
    return 0
