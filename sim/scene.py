"""`build-scene`: hands + articulated object -> MJCF scene with soft contact, and its manifest.

The scene follows DESIGN.md "MuJoCo realization". The object is a root body on a free joint (MJX
refuses zero-dof models and C MuJoCo skips pairs between bodies that cannot move) holding the
static part; the moving part is a child body on a hinge with the template's axis, pivot and
range. Both bodies keep the template frame (body pos 0; the hinge sits at the pivot), so a
part body's `xpos`/`xmat` *is* the world <- template transform of that part. Each part holds its
CoACD convex pieces as mesh geoms (`egophi.sim.decompose`). Each kept hand vertex is a sphere of
radius `delta + broad_pad` on its own mocap body; spheres touch only pieces, through explicit
`<pair>`s (default) or contype/conaffinity.

Broad-phase padding. CoACD hulls can miss ~1 mm of true material, so a vertex within delta of
the true surface may be farther than delta from every hull and would never reach the exact
refinement. Spheres are `broad_pad` larger (default `auto_broad_pad`); labels keep using
`delta` (`Scene.params.delta`, manifest `params.delta_m`); a contact's `dist` is
`s_hull - sphere_radius` (`Scene.sphere_radius`, manifest `params.sphere_radius_m`).

Explicit pairs. MJX's `put_model`, `make_data` and traced `collision` each run
`collision_driver.geom_pairs`, a Python loop over *body* pairs (~32 s for 1,271 bodies); with
one `<pair>` per sphere-piece pair and no contype/conaffinity it is linear in the pairs (0.5 s).

Contact softness, direct form. MuJoCo's direct `solref = (-K, -B)` sets the reference
acceleration `aref = -B v - K r` (r = contact distance, negative inside); with a constant
impedance `d` (solimp dmin = dmax = d) an isolated contact of effective mass `m` and zero
unconstrained acceleration gets the force `f = d m K |r|`. We choose the reference mass
`m_ref` = the object's mass and `K = k / (d m_ref)`, so that a contact whose effective mass is
the object's mass pushes with the penalty spring `k = stiffness^2 / delta` (N/m), and
`B = 2 sqrt(K)` (critical damping). The same solref/solimp is on every geom, so MuJoCo's
combination rules (min for direct solref) leave it unchanged. Labels do not use the solver
(`label` applies the force law to MJX's collision output); this only makes a simulated
scene behave like the penalty model.

Culling (with a sequence): a vertex can touch a piece only when it comes within the radius of
that piece's hull, hence of its bounding box and bounding sphere; vertices, pieces and hands
that never pass both bound tests in any valid frame are dropped. The tests are conservative, so
the labels are unchanged.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from egophi.sim import decompose as _dec
from egophi.sim import mesh_check
from egophi.sim.errors import InputError
from egophi.sim.fileio import atomic_dir, load_npz, save_json, save_npz

auto_broad_pad = _dec.auto_broad_pad  # re-exported: the pad rule belongs to the scene's API

log = logging.getLogger(__name__)

SCHEMA = "egophi.scene/1"
SIDES = ("left", "right")
SPHERE_CONTYPE, SPHERE_CONAFFINITY = 1, 0  # spheres touch pieces, never each other
PIECE_CONTYPE, PIECE_CONAFFINITY = 0, 1  # pieces never touch each other
IMPEDANCE = 0.99  # solimp dmin = dmax: constant impedance d
CULL_SLACK = 1e-6  # m: MuJoCo stores meshes in float32; keep bound tests conservative
PAIR_MODES = ("explicit", "contype")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A built scene: the compiled MuJoCo model and the maps from geoms to vertices and pieces.

    P = number of kept pieces, n_kept = kept vertices of a hand, F = frames.

    Attributes:
      root: scene directory (holds scene.xml, pieces/, manifest.json, arrays.npz).
      model: compiled `mujoco.MjModel`.
      manifest: dict, as written to manifest.json.
      object_name: name of the object.
      params: `egophi.sim.contact.ContactParams` the scene was built with (labels use its delta).
      piece_geom_ids: (P,) int geom id of each kept piece.
      piece_part: (P,) int object part of each kept piece (0 static, 1 moving).
      piece_triangles: (P, Tmax) int32 indices into `ArticulatedObject.faces` of the true faces
        of the piece's part within `sphere_radius` of the piece's hull (a conservative
        superset), -1 padded.
      sphere_geom_ids: side -> (n_kept,) int geom id of each kept vertex's sphere.
      kept_verts: side -> (n_kept,) int indices into the full hand vertex array.
      mocap_ids: side -> (n_kept,) int mocap index (into `data.mocap_pos`) of each kept vertex.
      num_hand_verts: side -> int V_H of the hand the scene was built for.
      free_qpos_adr: int qpos address of the object's free joint ([trans (3), quat wxyz (4)]).
      hinge_qpos_adr: int qpos address of the hinge angle, or None for a rigid object.
      hand_faces: side -> (T, 3) int64 hand faces the scene was built for.
      object: the `ArticulatedObject` (None if it could not be loaded again).
      sphere_radius: float radius of every hand-vertex sphere, m (= delta + broad pad).
    """

    root: Path
    model: Any
    manifest: dict
    object_name: str
    params: Any
    piece_geom_ids: np.ndarray
    piece_part: np.ndarray
    piece_triangles: np.ndarray
    sphere_geom_ids: dict
    kept_verts: dict
    mocap_ids: dict
    num_hand_verts: dict
    free_qpos_adr: int
    hinge_qpos_adr: int | None
    hand_faces: dict = dataclasses.field(default_factory=dict)
    object: Any = None
    sphere_radius: float = 0.0

    def qpos_for(self, arti: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """Generalized positions placing the object as `ArticulatedObject.pose` does.

        Args:
          arti: (F,) articulation angle, rad.
          rot: (F, 3) object axis-angle, rad.
          trans: (F, 3) object translation, m.

        Returns:
          (F, nq) float64: `qpos0` with the free joint set to [trans, quat wxyz(rot)] and the
          hinge to `arti`.
        """
        arti = np.asarray(arti, np.float64).reshape(-1)
        rot = np.asarray(rot, np.float64).reshape(-1, 3)
        trans = np.asarray(trans, np.float64).reshape(-1, 3)
        qpos = np.tile(np.asarray(self.model.qpos0, np.float64), (len(arti), 1))
        a = self.free_qpos_adr
        qpos[:, a:a + 3] = trans
        qpos[:, a + 3:a + 7] = axis_angle_to_quat(rot)
        if self.hinge_qpos_adr is not None:
            qpos[:, self.hinge_qpos_adr] = arti
        return qpos


# --------------------------------------------------------------------------- kernels


def axis_angle_to_quat(rot: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) unit quaternion, w first (MuJoCo order)."""
    rot = np.asarray(rot, np.float64)
    angle = np.linalg.norm(rot, axis=-1, keepdims=True)
    # sin(a/2)/a = 0.5 sinc(a / 2pi): smooth through a = 0.
    return np.concatenate([np.cos(0.5 * angle), 0.5 * np.sinc(angle / (2 * np.pi)) * rot], -1)


def near_pieces(verts: np.ndarray, valid: np.ndarray, R: np.ndarray, t: np.ndarray,
                piece_part: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray,
                centre: np.ndarray, radius: np.ndarray, delta: float,
                chunk: int = 32) -> np.ndarray:
    """Which (vertex, piece) pairs ever come within `delta` of each other (bound tests).

    A vertex is near a piece in a frame if it lies within `delta` of both the piece's bounding
    box and its bounding sphere (template frame of the piece's part). Both contain the hull, so
    a vertex that is never near a piece can never touch it.

    Args:
      verts: (F, V, 3) world hand vertices.
      valid: (F,) bool frames in which the hand is present.
      R, t: (F, num_parts, 3, 3), (F, num_parts, 3) world <- template part transforms
        (`ArticulatedObject.part_transforms`).
      piece_part: (Q,) part of each piece.
      box_lo, box_hi: (Q, 3) piece bounding boxes; centre (Q, 3), radius (Q,) bounding spheres.
      delta: sphere radius, m.
      chunk: frames per step (memory: chunk * V * Q floats).

    Returns:
      (V, Q) bool.
    """
    V, Q = verts.shape[1], len(piece_part)
    near = np.zeros((V, Q), dtype=bool)
    reach = delta + CULL_SLACK
    frames = np.flatnonzero(np.asarray(valid, bool))
    for s in range(0, len(frames), chunk):
        f = frames[s:s + chunk]
        x = np.asarray(verts[f], np.float64)  # (c, V, 3)
        Rp, tp = R[f][:, piece_part], t[f][:, piece_part]  # (c, Q, 3, 3), (c, Q, 3)
        # template-frame vertex positions relative to each piece: R^T (x - t)
        local = np.einsum("cqji,cvqj->cvqi", Rp, x[:, :, None, :] - tp[:, None])
        gap = np.maximum(box_lo - local, 0.0) + np.maximum(local - box_hi, 0.0)
        in_box = np.einsum("cvqi,cvqi->cvq", gap, gap) <= reach * reach
        in_sphere = np.linalg.norm(local - centre, axis=-1) <= radius + reach
        near |= (in_box & in_sphere).any(0)
    return near


# --------------------------------------------------------------------------- inputs


def _hash_arrays(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _resolve_object(obj):
    if isinstance(obj, (str, os.PathLike)):
        from egophi.sim.objects import load_object

        return load_object(obj)
    return obj


def _face_parts(obj) -> np.ndarray:
    fp = getattr(obj, "face_parts", None)
    fp = fp() if callable(fp) else fp
    return np.asarray(np.asarray(obj.parts)[np.asarray(obj.faces)[:, 0]] if fp is None else fp,
                      np.int64)


@dataclasses.dataclass(frozen=True)
class _Hand:
    """One hand as the builder sees it (F frames, V vertices, T faces).

    Attributes:
      num_verts: V (0 where the hand is absent).
      faces: (T, 3) int64.
      rest: (V, 3) sphere positions written to scene.xml (template or first valid frame).
      verts: (F, V, 3) posed vertices from the sequence, or None.
      valid: (F,) bool frames with the hand present, or None.
    """

    num_verts: int
    faces: np.ndarray
    rest: np.ndarray
    verts: np.ndarray | None = None
    valid: np.ndarray | None = None


_NO_HAND = _Hand(0, np.zeros((0, 3), np.int64), np.zeros((0, 3)))


def _hands_from_sequence(seq) -> dict:
    out = {}
    for side in SIDES:
        verts = getattr(seq, f"{side}_verts", None)
        faces = getattr(seq, f"{side}_faces", None)
        if verts is None or faces is None:
            out[side] = _NO_HAND
            continue
        verts = np.asarray(verts)
        valid = getattr(seq, f"{side}_valid", None)
        valid = np.ones(len(verts), bool) if valid is None else np.asarray(valid, bool)
        rest = np.asarray(verts[int(np.argmax(valid))], np.float64)
        out[side] = _Hand(verts.shape[1], np.asarray(faces, np.int64), rest, verts, valid)
    return out


def _hands_from_models(hands) -> dict:
    from egophi.sim.hands import load_hand

    out = {}
    for side in SIDES:
        # a dict maps side -> HandModel (or anything with faces and v_template)
        model = hands.get(side) if isinstance(hands, dict) else load_hand(hands, side)
        if model is None:
            out[side] = _NO_HAND
            continue
        rest = np.asarray(model.v_template, np.float64)
        out[side] = _Hand(len(rest), np.asarray(model.faces, np.int64), rest)
    return out


# --------------------------------------------------------------------------- MJCF


def _obj_text(verts: np.ndarray, faces: np.ndarray) -> bytes:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode()


def _make_spec(name: str, parts: list[dict], pieces: list[dict], spheres: dict,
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


def _exact_xml(xml: str, parts: list[dict], hinge: dict | None, solref: list[float],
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


def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("egophi", "mujoco", "mujoco-mjx", "coacd", "numpy", "scipy", "trimesh"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


# --------------------------------------------------------------------------- build


def build_scene(object, out_dir: str | os.PathLike, hands: str | os.PathLike = "builtin",
                sequence=None, params=None, coacd_threshold: float = 0.05,
                max_hull_verts: int = 64, cull: bool = True, max_pairs: int | None = None,
                max_contacts: int | None = None, cache_dir: str | os.PathLike | None = None,
                use_cache: bool = True, decomposition: _dec.DecompositionSettings | None = None,
                require_closed: bool = False, quality_samples: int = 4000,
                progress: bool = True, broad_pad: float | None = None,
                pair_mode: str = "explicit") -> Scene:
    """Build the MJCF scene of `object` and its hands in `out_dir` (written atomically).

    Args:
      object: `ArticulatedObject`, or a built-in name / template directory (`load_object`).
      out_dir: scene directory to create (replaced if it exists, only once complete).
      hands: "builtin", a MANO directory, or a dict side -> `HandModel` (a missing side has no
        hand); used when no `sequence` is given.
      sequence: a `Sequence` (or anything with its fields): hand vertex counts and faces come
        from it, and culling uses its frames.
      params: `ContactParams` (default `ContactParams()`): delta (labels), k -> solref.
      coacd_threshold: CoACD concavity threshold.
      max_hull_verts: most vertices per convex piece.
      cull: drop vertices, pieces and hands that never come within the sphere radius of each
        other (needs `sequence`).
      max_pairs: MJX `max_geom_pairs` numeric (cap on sphere-piece pairs per piece mesh, chosen
        by bounding-sphere distance), or None for no cap.
      max_contacts: MJX `max_contact_points` numeric (deepest contacts kept), or None.
      cache_dir: decomposition cache (default `$EGOPHI_CACHE/coacd`, `~/.cache/egophi/coacd`).
      use_cache: read/write the decomposition cache.
      decomposition: full CoACD settings (overrides coacd_threshold / max_hull_verts).
      require_closed: reject parts whose mesh is not watertight (default: accept them; the
        mesh check picks the winding-number sign rule for open meshes).
      quality_samples: surface samples for the decomposition quality metrics.
      progress: tqdm progress bar over parts.
      broad_pad: broad-phase padding, m: spheres get radius `delta + broad_pad` so that a
        vertex within delta of true material the hulls miss still touches a hull (labels keep
        using delta). None: automatic, `auto_broad_pad` of the measured true->hull misses.
      pair_mode: "explicit" (`<pair>` per sphere-piece pair; MJX `put_model` linear in the
        pairs) or "contype" (contype/conaffinity filtering; quadratic in the body count).

    Returns:
      The `Scene` (as `load_scene(out_dir)` would return it).

    Raises:
      InputError: unknown object, bad mesh, bad sequence, bad options; nothing is written.
    """
    from egophi.sim.contact import ContactParams

    start = time.perf_counter()
    obj = _resolve_object(object)
    params = ContactParams() if params is None else params
    try:
        params.validate()
    except ValueError as e:
        raise InputError(str(e)) from None
    delta, k = float(params.delta), float(params.spring_constant)
    settings = decomposition or _dec.DecompositionSettings(threshold=coacd_threshold,
                                                           max_hull_verts=max_hull_verts)
    if pair_mode not in PAIR_MODES:
        raise InputError(f"--pair-mode must be one of {', '.join(PAIR_MODES)}, got {pair_mode!r}")
    if broad_pad is not None and not (np.isfinite(broad_pad) and 0.0 <= broad_pad <= delta):
        raise InputError(f"--broad-pad must be in [0, delta = {delta}] m, got {broad_pad}")
    for opt, value in (("--max-pairs", max_pairs), ("--max-contacts", max_contacts)):
        if value is not None and int(value) < 1:
            raise InputError(f"{opt} must be a positive integer, got {value}")
    source = str(getattr(obj, "source", "") or "")
    verts = np.asarray(obj.verts, np.float64)
    faces = np.asarray(obj.faces, np.int64)
    face_parts = _face_parts(obj)
    num_parts = int(face_parts.max()) + 1 if len(face_parts) else 0
    if num_parts not in (1, 2) or any(not (face_parts == p).any() for p in range(num_parts)):
        raise InputError(f"object has part ids {sorted(set(face_parts.tolist()))}; expected 0 "
                         "(and 1 for the moving part), each with faces", source or None)
    mass = float(obj.mass)
    if not mass > 0:
        raise InputError(f"object mass must be positive, got {mass}", source or None)

    check = mesh_check.analyze_object(obj)  # cached: build-scene prints it before building
    if sequence is not None:
        _check_sequence_object(sequence, obj)
    hand = _hands_from_sequence(sequence) if sequence is not None else _hands_from_models(hands)
    records = _decompose_parts(obj, face_parts, num_parts, settings, cache_dir, use_cache,
                               require_closed, quality_samples, progress)
    all_pieces = [(r["index"], piece) for r in records for piece in r["result"].pieces]
    misses_mm = [r["quality"].hausdorff_true_to_hulls_mm for r in records]
    pad_auto = broad_pad is None
    pad = _dec.auto_broad_pad(misses_mm) if pad_auto else float(broad_pad)
    radius = delta + pad  # broad phase only: every reach test below uses the sphere radius
    culled = bool(cull and sequence is not None)
    kept_verts, piece_kept = _cull(obj, sequence if culled else None, hand, all_pieces, radius)
    pieces, piece_triangles = _piece_entries(records, all_pieces, piece_kept, radius)
    parts = [dict(index=r["index"], body="object" if r["index"] == 0 else f"object_part{r['index']}",
                  **props) for r, props in
             zip(records, _dec.part_inertials([(r["verts"], r["faces"]) for r in records], mass))]
    axis = np.asarray(obj.axis, np.float64)
    hinge = dict(axis=(axis / np.linalg.norm(axis)).tolist(),
                 pivot=np.asarray(obj.pivot, np.float64).tolist(),
                 range=np.asarray(obj.arti_range, np.float64).tolist()) if num_parts == 2 else None

    K = k / (IMPEDANCE * mass)
    solref = [-K, -2.0 * np.sqrt(K)]
    solimp = [IMPEDANCE, IMPEDANCE, 0.001, 0.5, 2.0]
    numerics = {key: int(v) for key, v in (("max_geom_pairs", max_pairs),
                                           ("max_contact_points", max_contacts)) if v is not None}
    name = str(getattr(obj, "name", "object"))
    spec = _make_spec(name, parts, [pc for pc in pieces if pc["kept"]],
                      {side: (kept_verts[side], h.rest) for side, h in hand.items()}, radius,
                      solref, solimp, hinge, numerics, pair_mode)
    import mujoco

    compiled = spec.compile()

    def geom_id(geom_name):
        return int(mujoco.mj_name2id(compiled, mujoco.mjtObj.mjOBJ_GEOM, geom_name))

    xml = _exact_xml(spec.to_xml(), parts, hinge, solref, radius)
    hands_kept = {s: bool(len(kept_verts[s])) for s in SIDES}
    manifest = {
        "schema": SCHEMA,
        "object_name": name,
        "object_source": source,
        "object": {"name": name, "source": source, "num_parts": num_parts, "mass_kg": mass,
                   "num_verts": len(verts), "num_faces": len(faces), "hinge": hinge,
                   "bodies": [{"part": p["index"], "body": p["body"], "mass_kg": p["mass"],
                               "com_m": p["com"]} for p in parts],
                   "free_joint": "object_free",
                   "hinge_joint": "object_hinge" if hinge else None},
        "params": {
            "delta_m": delta, "sphere_radius_m": radius, "broad_pad_m": pad,
            "broad_pad_auto": pad_auto, "max_true_to_hull_miss_mm": max(misses_mm),
            "broad_pad_rule": "sphere radius = delta + pad; labels use delta; auto pad = "
                              "largest true->hull miss rounded up to 0.5 mm, >= 0.5 mm",
            "stiffness_per_body": float(params.stiffness),
            "k_N_per_m": k, "k_given": params.k is not None, "tau_m": float(params.tau),
            "solref": solref, "solimp": solimp, "reference_mass_kg": mass,
            "solref_mapping": ("direct solref (-K, -B): aref = -B v - K r; K = k / (d m_ref), "
                               "B = 2 sqrt(K), d = solimp[0] = solimp[1], m_ref = object mass; "
                               "an isolated contact of effective mass m_ref gets f = k |r|"),
            "condim": 1, "gravity": [0.0, 0.0, 0.0],
        },
        "decomposition": {
            "settings": dataclasses.asdict(settings), "coacd_version": _dec.coacd_version(),
            "cache_dir": None if cache_dir is None else str(cache_dir),
            "require_closed": bool(require_closed),
            "cleaning_revision": _dec.CLEANING_REVISION,
            "clean_tolerance_m": _dec.CLEAN_TOLERANCE, "min_thickness_m": _dec.MIN_THICKNESS,
            "cache_hits": sum(r["result"].cache_hit for r in records),
            "cache_misses": sum(not r["result"].cache_hit for r in records),
            "parts": [{"part": r["index"], "cache_key": r["result"].key,
                       "cache_hit": r["result"].cache_hit, "seconds": r["result"].seconds,
                       "num_true_faces": len(r["faces"]),
                       **dataclasses.asdict(r["quality"])} for r in records],
        },
        "mesh_check": check.to_json(),
        "pieces": [{k_: v for k_, v in pc.items() if k_ != "data"} | {
            "geom": pc["name"] if pc["kept"] else None,
            "geom_id": geom_id(pc["name"]) if pc["kept"] else None} for pc in pieces],
        "hands": {s: {"num_verts": hand[s].num_verts, "num_kept": int(len(kept_verts[s])),
                      "kept": hands_kept[s], "body_pattern": f"{s}_v{{vertex:04d}}",
                      "geom_pattern": f"{s}_s{{vertex:04d}}",
                      "kept_verts": kept_verts[s].tolist(),
                      "geom_ids": [geom_id(f"{s}_s{i:04d}") for i in kept_verts[s]]}
                  for s in SIDES},
        "culling": {
            "enabled": culled,
            "vertices_kept": {s: int(len(kept_verts[s])) for s in SIDES},
            "vertices_total": {s: hand[s].num_verts for s in SIDES},
            "pieces_kept": int(piece_kept.sum()), "pieces_total": len(all_pieces),
            "hands_kept": [s for s in SIDES if hands_kept[s]],
            "frames": int(len(np.asarray(sequence.object_arti).reshape(-1))) if culled else 0,
            "slack_m": CULL_SLACK,
            # the sequences this culling is valid for (name, content hash): `label` with any
            # other one re-culls or refuses (`egophi.sim.scene_guard`)
            "sequences": [sequence_record(sequence)] if culled else [],
        },
        "mjx": {"max_geom_pairs": max_pairs, "max_contact_points": max_contacts,
                "pair_mode": pair_mode, "num_explicit_pairs": int(compiled.npair),
                "candidate_pairs": int(sum(len(v) for v in kept_verts.values())
                                       * piece_kept.sum())},
        "inputs": {
            "object_hash": _object_hash(obj),
            "hand_faces_hash": {s: _hash_arrays(hand[s].faces) for s in SIDES},
            "sequence_hash": sequence_hash(sequence) if sequence is not None else None,
            "sequence_path": str(getattr(sequence, "path", "") or "") or None,
        },
        "versions": _versions(),
        "files": {},
        "build_seconds": None,
    }
    piece_part = np.array([p for p, _ in all_pieces], np.int64)
    arrays = {"piece_part": piece_part[piece_kept], "piece_triangles": piece_triangles,
              "piece_index": np.flatnonzero(piece_kept)}
    for s in SIDES:
        arrays[f"{s}_kept_verts"] = kept_verts[s]
        arrays[f"{s}_faces"] = hand[s].faces
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        (tmp / "pieces").mkdir()
        for pc in pieces:
            if pc["kept"]:
                (tmp / "pieces" / pc["file"]).write_bytes(pc["data"])
        (tmp / "scene.xml").write_text(xml)
        save_npz(tmp / "arrays.npz", **arrays)
        manifest["files"] = {"scene.xml": _file_hash(tmp / "scene.xml"),
                             "arrays.npz": _file_hash(tmp / "arrays.npz")}
        manifest["build_seconds"] = time.perf_counter() - start
        save_json(tmp / "manifest.json", manifest)
        scene = _scene_from_dir(tmp, manifest, obj=obj, params=params)
    return dataclasses.replace(scene, root=out_dir)


def _check_sequence_object(seq, obj) -> None:
    """Refuse a sequence recorded with another object (its poses would cull the wrong mesh)."""
    want = getattr(seq, "object", None)
    if not isinstance(want, str) or not want:
        return
    want = want.removeprefix("builtin:")
    names = {str(getattr(obj, "name", "")), str(getattr(obj, "source", "")).removeprefix("builtin:")}
    if want not in names and Path(want).name not in names:
        raise InputError(f"sequence is for object {want!r}, not {sorted(names)[0]!r}",
                         getattr(seq, "path", None))


def _decompose_parts(obj, face_parts, num_parts, settings, cache_dir, use_cache,
                     require_closed, quality_samples, progress) -> list[dict]:
    """Per part: its own mesh, its cached decomposition and quality."""
    from tqdm import tqdm

    verts, faces = np.asarray(obj.verts, np.float64), np.asarray(obj.faces, np.int64)
    source = str(getattr(obj, "source", "") or "") or None
    records = []
    for p in tqdm(range(num_parts), desc="convex decomposition", unit="part",
                  disable=not progress, leave=False):
        sel = np.flatnonzero(face_parts == p)
        used, local = np.unique(faces[sel], return_inverse=True)
        part_verts, part_faces = verts[used], local.reshape(-1, 3)
        what = f"part {p} of {getattr(obj, 'name', 'object')}"
        try:
            result = _dec.decompose(part_verts, part_faces, settings, cache_dir=cache_dir,
                                    use_cache=use_cache, require_closed=require_closed, what=what)
        except InputError as e:
            raise InputError(str(e), source) from None
        quality = _dec.cached_quality(part_verts, part_faces, result, quality_samples,
                                      cache_dir=cache_dir, use_cache=use_cache)
        records.append(dict(index=p, verts=part_verts, faces=part_faces, face_ids=sel,
                            result=result, quality=quality))
    return records


def _cull(obj, sequence, hand: dict, all_pieces: list, reach: float):
    """(side -> kept vertex ids, (Q,) kept pieces); everything when `sequence` is None."""
    if sequence is None:
        return ({side: np.arange(h.num_verts, dtype=np.int64) for side, h in hand.items()},
                np.ones(len(all_pieces), bool))
    T = np.asarray(obj.part_transforms(sequence.object_arti, sequence.object_rot,
                                       sequence.object_trans), np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    piece_part = np.array([p for p, _ in all_pieces], np.int64)
    lo = np.stack([pc.verts.min(0) for _, pc in all_pieces])
    hi = np.stack([pc.verts.max(0) for _, pc in all_pieces])
    centre = np.stack([pc.bounding_sphere[0] for _, pc in all_pieces])
    radius = np.array([pc.bounding_sphere[1] for _, pc in all_pieces])
    kept, piece_kept = {}, np.zeros(len(all_pieces), bool)
    for side, h in hand.items():
        if h.verts is None:
            kept[side] = np.zeros(0, np.int64)
            continue
        near = near_pieces(h.verts, h.valid, R, t, piece_part, lo, hi, centre, radius, reach)
        kept[side] = np.flatnonzero(near.any(1))
        piece_kept |= near.any(0)
    return kept, piece_kept


def _piece_entries(records: list[dict], all_pieces: list, piece_kept: np.ndarray,
                   reach: float) -> tuple[list[dict], np.ndarray]:
    """Manifest entries + OBJ text of every piece, and (P_kept, Tmax) true triangles.

    The triangles of a piece are the part's faces within `reach` (the sphere radius) of its
    hull: the superset that any vertex whose sphere touches the hull can need.
    """
    pieces, piece_tris = [], []
    for j, (p, pc) in enumerate(all_pieces):
        rec = records[p]
        name = f"piece_{j:03d}"
        near = _dec.triangles_near_hull(rec["verts"], rec["faces"], pc.equations, reach,
                                         CULL_SLACK)
        centre, sphere_radius = pc.bounding_sphere
        pieces.append(dict(index=j, part=p, name=name, file=f"{name}.obj",
                           kept=bool(piece_kept[j]), data=_obj_text(pc.verts, pc.faces),
                           num_verts=len(pc.verts), volume_m3=pc.volume,
                           num_true_triangles=int(len(near)),
                           # bounds of every piece, kept or not: `scene_guard` tests with them
                           # whether another sequence stays within what culling kept
                           bounds_m={"box_lo": pc.verts.min(0).tolist(),
                                     "box_hi": pc.verts.max(0).tolist(),
                                     "sphere_centre": np.asarray(centre, float).tolist(),
                                     "sphere_radius": float(sphere_radius)}))
        if piece_kept[j]:
            piece_tris.append(rec["face_ids"][near])
    table = np.full((len(piece_tris), max([len(x) for x in piece_tris] + [1])), -1, np.int32)
    for row, tris in enumerate(piece_tris):
        table[row, :len(tris)] = tris
    return pieces, table


def _object_hash(obj) -> str:
    return _hash_arrays(np.asarray(obj.verts, np.float64), np.asarray(obj.faces, np.int64),
                        np.asarray(obj.parts), np.asarray(obj.axis, np.float64),
                        np.asarray(obj.pivot, np.float64),
                        np.asarray(obj.arti_range, np.float64), np.array([float(obj.mass)]))


def sequence_hash(seq) -> str:
    """SHA-256 of what culling depends on: object pose and hand vertices, faces, validity."""
    values = [getattr(seq, f"{side}_{key}", None) for side in SIDES
              for key in ("verts", "faces", "valid")]
    return _hash_arrays(np.asarray(seq.object_arti), np.asarray(seq.object_rot),
                        np.asarray(seq.object_trans), *(np.asarray(v) for v in values
                                                         if v is not None))


def sequence_record(seq) -> dict:
    """{"name": file stem or None, "sha256": `sequence_hash`} of a sequence."""
    path = getattr(seq, "path", None)
    return {"name": Path(path).stem if path else None, "sha256": sequence_hash(seq)}


# --------------------------------------------------------------------------- load


def _scene_from_dir(root: Path, manifest: dict, obj=None, params=None) -> Scene:
    import mujoco

    try:
        model = mujoco.MjModel.from_xml_path(str(root / "scene.xml"))
    except ValueError as e:
        raise InputError(f"scene.xml does not compile: {str(e).splitlines()[0]}",
                         root / "scene.xml") from None
    arrays = load_npz(root / "arrays.npz")
    if params is None:
        from egophi.sim.contact import ContactParams

        p = manifest["params"]
        params = ContactParams(stiffness=p["stiffness_per_body"], delta=p["delta_m"],
                               tau=p["tau_m"], k=p["k_N_per_m"] if p["k_given"] else None)

    def gid(kind, name):
        i = mujoco.mj_name2id(model, kind, name)
        if i < 0:
            raise InputError(f"scene.xml has no {kind.name} {name!r} (manifest mismatch)", root)
        return i

    piece_geom_ids = np.array([gid(mujoco.mjtObj.mjOBJ_GEOM, pc["geom"])
                               for pc in manifest["pieces"] if pc["kept"]], np.int64)
    sphere, mocap, kept, faces = {}, {}, {}, {}
    for s in SIDES:
        kept[s] = np.asarray(arrays[f"{s}_kept_verts"], np.int64)
        faces[s] = np.asarray(arrays[f"{s}_faces"], np.int64)
        sphere[s] = np.array([gid(mujoco.mjtObj.mjOBJ_GEOM, f"{s}_s{i:04d}") for i in kept[s]],
                             np.int64)
        bodies = [gid(mujoco.mjtObj.mjOBJ_BODY, f"{s}_v{i:04d}") for i in kept[s]]
        mocap[s] = np.asarray(model.body_mocapid[bodies], np.int64).reshape(-1)
    free = gid(mujoco.mjtObj.mjOBJ_JOINT, "object_free")
    hinge = (int(model.jnt_qposadr[gid(mujoco.mjtObj.mjOBJ_JOINT, "object_hinge")])
             if manifest["object"]["hinge_joint"] else None)
    return Scene(
        root=Path(root), model=model, manifest=manifest, object_name=manifest["object_name"],
        params=params, piece_geom_ids=piece_geom_ids,
        piece_part=np.asarray(arrays["piece_part"], np.int64),
        piece_triangles=np.asarray(arrays["piece_triangles"], np.int32),
        sphere_geom_ids=sphere, kept_verts=kept, mocap_ids=mocap,
        num_hand_verts={s: int(manifest["hands"][s]["num_verts"]) for s in SIDES},
        free_qpos_adr=int(model.jnt_qposadr[free]), hinge_qpos_adr=hinge, hand_faces=faces,
        object=obj, sphere_radius=float(manifest["params"].get("sphere_radius_m",
                                                                params.delta)))


def load_scene(path: str | os.PathLike, load_object: bool = True) -> Scene:
    """Read a scene directory written by `build_scene`.

    Args:
      path: scene directory.
      load_object: also load the `ArticulatedObject` again (from the manifest's source).

    Returns:
      The `Scene`.

    Raises:
      InputError: not a scene directory, unknown schema, or files changed since the build.
    """
    root = Path(path)
    mpath = root / "manifest.json"
    if not root.is_dir():
        raise InputError("scene directory not found", root)
    if not mpath.is_file():
        raise InputError("not a scene directory (no manifest.json; run build-scene)", root)
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"unreadable manifest ({type(e).__name__}: {e})", mpath) from None
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        raise InputError(f"unknown scene schema {manifest.get('schema') if isinstance(manifest, dict) else None!r}"
                         f" (expected {SCHEMA!r}); rebuild the scene", mpath)
    for fname, digest in manifest.get("files", {}).items():
        if not (f := root / fname).is_file():
            raise InputError(f"missing {fname}", root)
        if _file_hash(f) != digest:
            raise InputError(f"{fname} changed since the scene was built (hash mismatch); "
                             "rebuild the scene", f)
    built, now = manifest.get("versions", {}), _versions()
    for pkg in ("mujoco", "mujoco-mjx"):
        if built.get(pkg) != now.get(pkg):
            log.warning("scene %s was built with %s %s, running %s", root, pkg, built.get(pkg),
                        now.get(pkg))
    return _scene_from_dir(root, manifest, obj=_reload_object(manifest) if load_object else None)


def scene_sign_rule(scene: Scene) -> str:
    """Sign rule of a built scene's object: "pseudonormal" or "winding" (`egophi.sim.mesh_check`).

    Read from the manifest (`mesh_check.rule`); scenes built before the mesh check was recorded
    get it computed from their object (cached by mesh content).

    Raises:
      InputError: an old manifest whose object cannot be loaded again.
    """
    record = scene.manifest.get("mesh_check")
    if isinstance(record, dict) and record.get("rule") in mesh_check.RULES:
        return record["rule"]
    obj = scene.object if scene.object is not None else _reload_object(scene.manifest)
    if obj is None:
        raise InputError("the manifest records no mesh check and the object cannot be loaded "
                         "again; rebuild the scene", scene.root)
    return mesh_check.analyze_object(obj).rule


def load_or_build_scene(object, path: str | os.PathLike, **build_kwargs) -> Scene:
    """The scene in `path` if it loads, else `build_scene(object, path, **build_kwargs)`."""
    if Path(path).is_dir():
        try:
            return load_scene(path)
        except InputError:
            pass  # stale or broken: rebuild it
    return build_scene(object, path, **build_kwargs)


def _reload_object(manifest: dict):
    """The scene's object again, if its source is still there and unchanged (else None)."""
    source = manifest.get("object_source") or manifest.get("object_name")
    spec = source.removeprefix("builtin:") if source else None
    try:
        obj = _resolve_object(spec)
    except (InputError, ImportError, OSError) as e:
        log.warning("could not reload object %r: %s", spec, e)
        return None
    if _object_hash(obj) != manifest["inputs"]["object_hash"]:
        raise InputError(f"object {spec!r} changed since the scene was built; rebuild the scene",
                         source)
    return obj
