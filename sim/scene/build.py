"""`build-scene`: hands + articulated object -> MJCF scene with soft contact, and its manifest.

The scene follows DESIGN.md "MuJoCo realization". The object is a root body on a free joint (MJX
refuses zero-dof models and C MuJoCo skips pairs between bodies that cannot move) holding the
static part; the moving part is a child body on a hinge with the template's axis, pivot and
range. Both bodies keep the template frame (body pos 0; the hinge sits at the pivot), so a
part body's `xpos`/`xmat` *is* the world <- template transform of that part. Each part holds its
CoACD convex pieces as mesh geoms (`egophi.sim.scene.decompose`). Each kept hand vertex is a sphere of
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

Culling (with a sequence, `egophi.sim.scene.cull`): a vertex can touch a piece only when it
comes within the radius of that piece's hull, hence of its bounding box and bounding sphere;
vertices, pieces and hands that never pass both bound tests in any valid frame are dropped. The
tests are conservative, so the labels are unchanged.

Every setting is a field of `SceneConfig` (`egophi.sim.scene.config`; the CLI options are
generated from it). The container and loading are `egophi.sim.scene.model`, the MJCF is
`egophi.sim.scene.mjcf`; their public names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import atomic_dir, save_json, save_npz
from egophi.sim.formats.sequence import SIDES
from egophi.sim.geometry import mesh_check
from egophi.sim.objects.mesh_file import split_units
from egophi.sim.scene import decompose as _dec
from egophi.sim.scene import piece_geometry
from egophi.sim.scene.config import PAIR_MODES, SceneConfig
from egophi.sim.scene.cull import CULL_SLACK, cull_vertices, near_pieces
from egophi.sim.scene.mjcf import exact_xml, make_spec, obj_text
from egophi.sim.scene.model import (
    SCHEMA,
    Scene,
    axis_angle_to_quat,
    file_hash,
    hash_arrays,
    load_scene,
    object_hash,
    resolve_object,
    scene_from_dir,
    scene_sign_rule,
    sequence_hash,
    sequence_record,
    versions,
)

__all__ = ["Scene", "SceneConfig", "build_scene", "load_scene", "load_or_build_scene",
           "scene_sign_rule", "near_pieces", "auto_broad_pad", "axis_angle_to_quat",
           "sequence_hash", "sequence_record", "SCHEMA", "SIDES", "PAIR_MODES"]

log = logging.getLogger(__name__)

auto_broad_pad = piece_geometry.auto_broad_pad  # re-exported: the pad rule belongs to the scene's API

IMPEDANCE = 0.99  # solimp dmin = dmax: constant impedance d


# --------------------------------------------------------------------------- inputs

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
    from egophi.sim.hands.load import load_hand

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


# --------------------------------------------------------------------------- build


def build_scene(object, out_dir: str | os.PathLike, hands: str | os.PathLike = "builtin",
                sequence=None, config: SceneConfig | None = None, *, progress: bool = True,
                **overrides) -> Scene:
    """Build the MJCF scene of `object` and its hands in `out_dir` (written atomically).

    Args:
      object: `ArticulatedObject`, or anything `load_object` reads (built-in name, zoo:NAME,
        template directory, mesh file).
      out_dir: scene directory to create (replaced if it exists, only once complete).
      hands: "builtin", a MANO directory, or a dict side -> `HandModel` (a missing side has no
        hand); used when no `sequence` is given.
      sequence: a `Sequence` (or anything with its fields): hand vertex counts and faces come
        from it, and culling uses its frames.
      config: every build setting (default `SceneConfig()`).
      progress: tqdm progress bar over parts.
      **overrides: fields of `SceneConfig`, or of its `ContactParams` / `DecompositionSettings`
        by their own names (`delta=0.01`, `threshold=0.1`), applied to `config`; also
        `params` (= `contact`) and `coacd_threshold` (= `threshold`), the names of the keyword
        API this replaces. Whole `contact` / `decomposition` values apply first.

    Returns:
      The `Scene` (as `load_scene(out_dir)` would return it).

    Raises:
      InputError: unknown object, bad mesh, bad sequence, bad settings (naming the
        `SceneConfig` field); nothing is written.
      TypeError: an override that is no field.
    """
    start = time.perf_counter()
    config = _with_overrides(config or SceneConfig(), overrides).validate()
    obj = resolve_object(object)
    face_parts, num_parts = _object_parts(obj)
    check = mesh_check.analyze_object(obj)  # cached: build-scene prints it before building
    if sequence is not None:
        _check_sequence_object(sequence, obj)
    hand = _hands_from_sequence(sequence) if sequence is not None else _hands_from_models(hands)
    records = _decompose_parts(obj, face_parts, num_parts, config, progress)
    all_pieces = [(r["index"], piece) for r in records for piece in r["result"].pieces]
    misses_mm = [r["quality"].hausdorff_true_to_hulls_mm for r in records]
    pad = piece_geometry.auto_broad_pad(misses_mm) if config.broad_pad is None else float(config.broad_pad)
    radius = float(config.contact.delta) + pad  # broad phase only: every reach test uses it
    culled = bool(config.cull and sequence is not None)
    kept_verts, piece_kept = cull_vertices(obj, sequence if culled else None, hand, all_pieces, radius)
    pieces, piece_triangles = _piece_entries(records, all_pieces, piece_kept, radius)
    model = _model(obj, config, records, num_parts, pieces, hand, kept_verts, radius)
    built = dict(obj=obj, config=config, check=check, sequence=sequence, hand=hand,
                 records=records, all_pieces=all_pieces, misses_mm=misses_mm, pad=pad,
                 radius=radius, culled=culled, kept_verts=kept_verts, piece_kept=piece_kept,
                 pieces=pieces, num_parts=num_parts, **model)
    manifest = _manifest(built)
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
        (tmp / "scene.xml").write_text(model["xml"])
        save_npz(tmp / "arrays.npz", **arrays)
        manifest["files"] = {"scene.xml": file_hash(tmp / "scene.xml"),
                             "arrays.npz": file_hash(tmp / "arrays.npz")}
        manifest["build_seconds"] = time.perf_counter() - start
        save_json(tmp / "manifest.json", manifest)
        scene = scene_from_dir(tmp, manifest, obj=obj, params=config.contact)
    return dataclasses.replace(scene, root=out_dir)


_LEGACY = {"params": "contact", "coacd_threshold": "threshold"}


def _with_overrides(config: SceneConfig, overrides: dict) -> SceneConfig:
    """`config` with `build_scene`'s keyword overrides (whole nested values first)."""
    renamed = {_LEGACY.get(k, k): v for k, v in overrides.items()}
    whole = {k: renamed.pop(k) for k in ("contact", "decomposition") if k in renamed}
    if whole.get("contact", ...) is None:
        whole.pop("contact")  # params=None meant the default
    if whole.get("decomposition", ...) is None:
        whole.pop("decomposition")
    return config.replace(**whole).replace(**renamed)


def _object_parts(obj) -> tuple[np.ndarray, int]:
    """(face parts (T,), number of parts) of an object the builder can use."""
    source = str(getattr(obj, "source", "") or "") or None
    face_parts = _face_parts(obj)
    num_parts = int(face_parts.max()) + 1 if len(face_parts) else 0
    if num_parts not in (1, 2) or any(not (face_parts == p).any() for p in range(num_parts)):
        raise InputError(f"object has part ids {sorted(set(face_parts.tolist()))}; expected 0 "
                         "(and 1 for the moving part), each with faces", source)
    if not float(obj.mass) > 0:
        raise InputError(f"object mass must be positive, got {float(obj.mass)}", source)
    return face_parts, num_parts


def _model(obj, config, records, num_parts, pieces, hand, kept_verts, radius) -> dict:
    """Bodies, hinge, contact softness, the compiled MjModel and the exact scene.xml."""
    import mujoco

    mass, k = float(obj.mass), float(config.contact.spring_constant)
    parts = [dict(index=r["index"], body="object" if r["index"] == 0 else f"object_part{r['index']}",
                  **props) for r, props in
             zip(records, piece_geometry.part_inertials([_solid(r) for r in records], mass))]
    axis = np.asarray(obj.axis, np.float64)
    hinge = dict(axis=(axis / np.linalg.norm(axis)).tolist(),
                 pivot=np.asarray(obj.pivot, np.float64).tolist(),
                 range=np.asarray(obj.arti_range, np.float64).tolist()) if num_parts == 2 else None
    K = k / (IMPEDANCE * mass)
    solref = [-K, -2.0 * np.sqrt(K)]
    solimp = [IMPEDANCE, IMPEDANCE, 0.001, 0.5, 2.0]
    numerics = {key: int(v) for key, v in (("max_geom_pairs", config.max_pairs),
                                           ("max_contact_points", config.max_contacts))
                if v is not None}
    name = str(getattr(obj, "name", "object"))
    spec = make_spec(name, parts, [pc for pc in pieces if pc["kept"]],
                     {side: (kept_verts[side], h.rest) for side, h in hand.items()}, radius,
                     solref, solimp, hinge, numerics, config.pair_mode)
    compiled = spec.compile()

    def geom_id(geom_name):
        return int(mujoco.mj_name2id(compiled, mujoco.mjtObj.mjOBJ_GEOM, geom_name))

    return dict(name=name, parts=parts, hinge=hinge, solref=solref, solimp=solimp,
                compiled=compiled, geom_id=geom_id,
                xml=exact_xml(spec.to_xml(), parts, hinge, solref, radius))


def _solid(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """The closed surface a part's mass properties are computed from.

    The part's own mesh when it is closed and consistently oriented; otherwise (open, non-
    manifold or inconsistent edges: no enclosed volume) the union of its convex pieces.
    """
    rep = mesh_check.analyze_part(record["verts"], record["faces"], check_intersections=False)
    if not (rep.open_edges or rep.nonmanifold_edges or rep.inconsistent_edges):
        return record["verts"], record["faces"]
    log.info("part %d is not a closed surface: its mass, centre of mass and inertia come from "
             "its %d convex pieces", record["index"], len(record["result"].pieces))
    pieces = record["result"].pieces
    offsets = np.cumsum([0] + [len(pc.verts) for pc in pieces])
    return (np.concatenate([pc.verts for pc in pieces]),
            np.concatenate([np.asarray(pc.faces, np.int64) + o for pc, o in zip(pieces, offsets)]))


def _manifest(b: dict) -> dict:
    """manifest.json of a build (`files` and `build_seconds` are filled in when written)."""
    obj, config, hand, kept_verts, geom_id = (b["obj"], b["config"], b["hand"], b["kept_verts"],
                                              b["geom_id"])
    source, name, sequence = str(getattr(obj, "source", "") or ""), b["name"], b["sequence"]
    hands_kept = {s: bool(len(kept_verts[s])) for s in SIDES}
    culled, piece_kept = b["culled"], b["piece_kept"]
    return {
        "schema": SCHEMA,
        "object_name": name,
        "object_source": source,
        "object": {"name": name, "source": source, "num_parts": b["num_parts"],
                   "mass_kg": float(obj.mass), "num_verts": len(obj.verts),
                   "num_faces": len(obj.faces), "hinge": b["hinge"],
                   "bodies": [{"part": p["index"], "body": p["body"], "mass_kg": p["mass"],
                               "com_m": p["com"]} for p in b["parts"]],
                   "free_joint": "object_free",
                   "hinge_joint": "object_hinge" if b["hinge"] else None},
        "params": _params_record(b),
        "decomposition": _decomposition_record(config, b["records"]),
        "mesh_check": b["check"].to_json(),
        "pieces": [{k_: v for k_, v in pc.items() if k_ != "data"} | {
            "geom": pc["name"] if pc["kept"] else None,
            "geom_id": geom_id(pc["name"]) if pc["kept"] else None} for pc in b["pieces"]],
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
            "pieces_kept": int(piece_kept.sum()), "pieces_total": len(b["all_pieces"]),
            "hands_kept": [s for s in SIDES if hands_kept[s]],
            "frames": int(len(np.asarray(sequence.object_arti).reshape(-1))) if culled else 0,
            "slack_m": CULL_SLACK,
            # the sequences this culling is valid for (name, content hash): `label` with any
            # other one re-culls or refuses (`egophi.sim.label.scene_guard`)
            "sequences": [sequence_record(sequence)] if culled else [],
        },
        "mjx": {"max_geom_pairs": config.max_pairs, "max_contact_points": config.max_contacts,
                "pair_mode": config.pair_mode, "num_explicit_pairs": int(b["compiled"].npair),
                "candidate_pairs": int(sum(len(v) for v in kept_verts.values())
                                       * piece_kept.sum())},
        "inputs": {
            "object_hash": object_hash(obj),
            "hand_faces_hash": {s: hash_arrays(hand[s].faces) for s in SIDES},
            "sequence_hash": sequence_hash(sequence) if sequence is not None else None,
            "sequence_path": str(getattr(sequence, "path", "") or "") or None,
        },
        "versions": versions(),
        "files": {},
        "build_seconds": None,
    }


def _params_record(b: dict) -> dict:
    contact, mass = b["config"].contact, float(b["obj"].mass)
    return {
        "delta_m": float(contact.delta), "sphere_radius_m": b["radius"], "broad_pad_m": b["pad"],
        "broad_pad_auto": b["config"].broad_pad is None,
        "max_true_to_hull_miss_mm": max(b["misses_mm"]),
        "broad_pad_rule": "sphere radius = delta + pad; labels use delta; auto pad = "
                          "largest true->hull miss rounded up to 0.5 mm, >= 0.5 mm",
        "stiffness_per_body": float(contact.stiffness),
        "k_N_per_m": float(contact.spring_constant), "k_given": contact.k is not None,
        "tau_m": float(contact.tau),
        "solref": b["solref"], "solimp": b["solimp"], "reference_mass_kg": mass,
        "solref_mapping": ("direct solref (-K, -B): aref = -B v - K r; K = k / (d m_ref), "
                           "B = 2 sqrt(K), d = solimp[0] = solimp[1], m_ref = object mass; "
                           "an isolated contact of effective mass m_ref gets f = k |r|"),
        "condim": 1, "gravity": [0.0, 0.0, 0.0],
    }


def _decomposition_record(config: SceneConfig, records: list[dict]) -> dict:
    return {
        "settings": dataclasses.asdict(config.decomposition),
        "coacd_version": _dec.coacd_version(),
        "cache_dir": None if config.cache_dir is None else str(config.cache_dir),
        "require_closed": bool(config.require_closed),
        "cleaning_revision": _dec.CLEANING_REVISION,
        "clean_tolerance_m": _dec.CLEAN_TOLERANCE, "min_thickness_m": _dec.MIN_THICKNESS,
        "cache_hits": sum(r["result"].cache_hit for r in records),
        "cache_misses": sum(not r["result"].cache_hit for r in records),
        "parts": [{"part": r["index"], "cache_key": r["result"].key,
                   "cache_hit": r["result"].cache_hit, "seconds": r["result"].seconds,
                   "num_true_faces": len(r["faces"]),
                   **dataclasses.asdict(r["quality"])} for r in records],
    }


def _check_sequence_object(seq, obj) -> None:
    """Refuse a sequence recorded with another object (its poses would cull the wrong mesh)."""
    want = getattr(seq, "object", None)
    if not isinstance(want, str) or not want:
        return
    want = want.removeprefix("builtin:")
    source = str(getattr(obj, "source", "")).removeprefix("builtin:")
    # a mesh file may be named by any path to it, with or without its #units= suffix
    names = {str(getattr(obj, "name", "")), source, Path(split_units(source)[0]).name}
    if want not in names and Path(split_units(want)[0]).name not in names:
        raise InputError(f"sequence is for object {want!r}, not {sorted(names)[0]!r}",
                         getattr(seq, "path", None))


def _decompose_parts(obj, face_parts, num_parts, config: SceneConfig, progress) -> list[dict]:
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
            result = _dec.decompose(part_verts, part_faces, config.decomposition,
                                    cache_dir=config.cache_dir, use_cache=config.use_cache,
                                    require_closed=config.require_closed, what=what)
        except InputError as e:
            raise InputError(str(e), source) from None
        quality = _dec.cached_quality(part_verts, part_faces, result, config.quality_samples,
                                      cache_dir=config.cache_dir, use_cache=config.use_cache)
        records.append(dict(index=p, verts=part_verts, faces=part_faces, face_ids=sel,
                            result=result, quality=quality))
    return records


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
        near = piece_geometry.triangles_near_hull(rec["verts"], rec["faces"], pc.equations, reach,
                                         CULL_SLACK)
        centre, sphere_radius = pc.bounding_sphere
        pieces.append(dict(index=j, part=p, name=name, file=f"{name}.obj",
                           kept=bool(piece_kept[j]), data=obj_text(pc.verts, pc.faces),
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


def load_or_build_scene(object, path: str | os.PathLike, **build_kwargs) -> Scene:
    """The scene in `path` if it loads, else `build_scene(object, path, **build_kwargs)`."""
    if Path(path).is_dir():
        try:
            return load_scene(path)
        except InputError:
            pass  # stale or broken: rebuild it
    return build_scene(object, path, **build_kwargs)
