"""The MJCF of a scene: `mujoco.MjSpec` of the object bodies, convex pieces, vertex spheres, pairs.

Pure construction from the builder's records (`egophi.sim.scene.build.build_scene`); no file I/O.
"""

from __future__ import annotations

import numpy as np

SPHERE_CONTYPE, SPHERE_CONAFFINITY = 1, 0  # spheres touch pieces, never each other
PIECE_CONTYPE, PIECE_CONAFFINITY = 0, 1  # pieces never touch each other


def obj_text(verts: np.ndarray, faces: np.ndarray) -> bytes:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode()


def make_spec(name: str, parts: list[dict], pieces: list[dict], spheres: dict,
               radius: float, solref: list[float], solimp: list[float], hinge: dict | None,
               numerics: dict, pair_mode: str = "explicit"):
    """Build the MjSpec (meshes are given as in-memory assets named pieces/<file>).

    `pair_mode` "explicit": all contype = conaffinity = 0, one `<pair>` (same condim, solref,
    solimp, zero margin/gap) per sphere-piece pair; "contype": contype/conaffinity filtering.
    """
    import mujoco

    spec = mujoco.MjSpec()
    spec.modelname = f"egophi_{name}"
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.balanceinertia = True  # thin parts: inertia on the triangle-inequality edge
    spec.meshdir = "pieces"
    spec.option.gravity = [0.0, 0.0, 0.0]
    bodies = []
    for part in parts:
        parent = spec.worldbody if part["index"] == 0 else bodies[0]
        body = parent.add_body(name=part["body"])
        # explicitinertial first: MjSpec only writes <inertial> if it is set before the values.
        body.explicitinertial = True
        body.mass = part["mass"]
        body.ipos = part["com"]
        body.fullinertia = part["fullinertia"]
        if part["index"] == 0:
            body.add_freejoint(name="object_free")
        else:
            body.add_joint(name="object_hinge", type=mujoco.mjtJoint.mjJNT_HINGE,
                           axis=hinge["axis"], pos=hinge["pivot"], range=hinge["range"],
                           limited=mujoco.mjtLimited.mjLIMITED_TRUE)
        bodies.append(body)
    explicit = pair_mode == "explicit"
    piece_con = (0, 0) if explicit else (PIECE_CONTYPE, PIECE_CONAFFINITY)
    sphere_con = (0, 0) if explicit else (SPHERE_CONTYPE, SPHERE_CONAFFINITY)
    for piece in pieces:
        spec.add_mesh(name=piece["name"], file=piece["file"])
        spec.assets[piece["file"]] = piece["data"]
        bodies[piece["part"]].add_geom(
            name=piece["name"], type=mujoco.mjtGeom.mjGEOM_MESH, meshname=piece["name"],
            contype=piece_con[0], conaffinity=piece_con[1], condim=1, margin=0.0, gap=0.0,
            solref=solref, solimp=solimp, rgba=[0.7, 0.6, 0.4, 1.0], group=1)
    for side, (kept, rest) in spheres.items():
        for i in kept:
            body = spec.worldbody.add_body(name=f"{side}_v{i:04d}", mocap=True, pos=rest[i])
            body.add_geom(name=f"{side}_s{i:04d}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                          size=[radius, 0.0, 0.0], contype=sphere_con[0],
                          conaffinity=sphere_con[1], condim=1, margin=0.0, gap=0.0,
                          solref=solref, solimp=solimp, rgba=[0.9, 0.5, 0.5, 0.3], group=2)
            if explicit:
                for piece in pieces:  # piece first: the contact frame normal points out of it
                    spec.add_pair(geomname1=piece["name"], geomname2=f"{side}_s{i:04d}",
                                  condim=1, solref=solref, solimp=solimp, margin=0.0, gap=0.0)
    for key, value in numerics.items():
        spec.add_numeric(name=key, data=[float(value)])
    return spec


def _num(values) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))


def exact_xml(xml: str, parts: list[dict], hinge: dict | None, solref: list[float],
               radius: float) -> str:
    """Rewrite the numbers that matter at full precision.

    `MjSpec.to_xml` prints 6 significant digits, which moves a hinge pivot like 0.0123456789
    by ~1e-8 m and rounds solref; the pose contract is 1e-6 m and we keep it exact.
    """
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    bodies = {b.get("name"): b for b in root.iter("body")}
    for part in parts:
        inertial = bodies[part["body"]].find("inertial")
        for key in ("quat", "diaginertia", "fullinertia"):
            inertial.attrib.pop(key, None)
        inertial.set("pos", _num(part["com"]))
        inertial.set("mass", _num(part["mass"]))
        inertial.set("fullinertia", _num(part["fullinertia"]))
    for joint in root.iter("joint"):
        if joint.get("name") == "object_hinge":
            joint.set("pos", _num(hinge["pivot"]))
            joint.set("axis", _num(hinge["axis"]))
            joint.set("range", _num(hinge["range"]))
    for element in (*root.iter("geom"), *root.iter("pair")):
        element.set("solref", _num(solref))
    for geom in root.iter("geom"):
        if geom.get("type") is None or geom.get("type") == "sphere":
            geom.set("size", _num(radius))
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"
