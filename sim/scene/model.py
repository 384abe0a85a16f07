"""The built scene: its container (`Scene`), its files and manifest, and reading it back.

A scene directory holds scene.xml, pieces/*.obj, arrays.npz and manifest.json
(`egophi.sim.scene.build.build_scene` writes it; DESIGN.md "MuJoCo realization"). `load_scene`
checks the schema and the file hashes and compiles the model; `scene_sign_rule` says which sign
rule the labels must use on the scene's object.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_npz
from egophi.sim.formats.sequence import SIDES
from egophi.sim.geometry import mesh_check
from egophi.sim.objects import load as _objects

log = logging.getLogger(__name__)

SCHEMA = "egophi.scene/1"


@dataclasses.dataclass(frozen=True)
class Scene:
    """A built scene: the compiled MuJoCo model and the maps from geoms to vertices and pieces.

    P = number of kept pieces, n_kept = kept vertices of a hand, F = frames.

    Attributes:
      root: scene directory (holds scene.xml, pieces/, manifest.json, arrays.npz).
      model: compiled `mujoco.MjModel`.
      manifest: dict, as written to manifest.json.
      object_name: name of the object.
      params: `egophi.sim.physics.contact.ContactParams` the scene was built with (labels use its delta).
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


def axis_angle_to_quat(rot: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) unit quaternion, w first (MuJoCo order)."""
    rot = np.asarray(rot, np.float64)
    angle = np.linalg.norm(rot, axis=-1, keepdims=True)
    # sin(a/2)/a = 0.5 sinc(a / 2pi): smooth through a = 0.
    return np.concatenate([np.cos(0.5 * angle), 0.5 * np.sinc(angle / (2 * np.pi)) * rot], -1)


def hash_arrays(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resolve_object(obj):
    """`obj` itself, or the object a string names (`egophi.sim.objects.load.load_object`)."""
    return _objects.load_object(obj) if isinstance(obj, (str, os.PathLike)) else obj


def versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("egophi", "mujoco", "mujoco-mjx", "coacd", "numpy", "scipy", "trimesh"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def object_hash(obj) -> str:
    return hash_arrays(np.asarray(obj.verts, np.float64), np.asarray(obj.faces, np.int64),
                        np.asarray(obj.parts), np.asarray(obj.axis, np.float64),
                        np.asarray(obj.pivot, np.float64),
                        np.asarray(obj.arti_range, np.float64), np.array([float(obj.mass)]))


def sequence_hash(seq) -> str:
    """SHA-256 of what culling depends on: object pose and hand vertices, faces, validity."""
    values = [getattr(seq, f"{side}_{key}", None) for side in SIDES
              for key in ("verts", "faces", "valid")]
    return hash_arrays(np.asarray(seq.object_arti), np.asarray(seq.object_rot),
                        np.asarray(seq.object_trans), *(np.asarray(v) for v in values
                                                         if v is not None))


def sequence_record(seq) -> dict:
    """{"name": file stem or None, "sha256": `sequence_hash`} of a sequence."""
    path = getattr(seq, "path", None)
    return {"name": Path(path).stem if path else None, "sha256": sequence_hash(seq)}


def scene_from_dir(root: Path, manifest: dict, obj=None, params=None) -> Scene:
    import mujoco

    try:
        model = mujoco.MjModel.from_xml_path(str(root / "scene.xml"))
    except ValueError as e:
        raise InputError(f"scene.xml does not compile: {str(e).splitlines()[0]}",
                         root / "scene.xml") from None
    arrays = load_npz(root / "arrays.npz")
    if params is None:
        from egophi.sim.physics.contact import ContactParams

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
        if file_hash(f) != digest:
            raise InputError(f"{fname} changed since the scene was built (hash mismatch); "
                             "rebuild the scene", f)
    built, now = manifest.get("versions", {}), versions()
    for pkg in ("mujoco", "mujoco-mjx"):
        if built.get(pkg) != now.get(pkg):
            log.warning("scene %s was built with %s %s, running %s", root, pkg, built.get(pkg),
                        now.get(pkg))
    return scene_from_dir(root, manifest, obj=_reload_object(manifest) if load_object else None)


def scene_sign_rule(scene: Scene) -> str:
    """Sign rule of a built scene's object: "pseudonormal" or "winding" (`egophi.sim.geometry.mesh_check`).

    Read from the manifest (`geometry.mesh_check.rule`); scenes built before the mesh check was recorded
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


def _reload_object(manifest: dict):
    """The scene's object again, if its source is still there and unchanged (else None)."""
    source = manifest.get("object_source") or manifest.get("object_name")
    spec = source.removeprefix("builtin:") if source else None
    try:
        obj = resolve_object(spec)
    except (InputError, ImportError, OSError) as e:
        log.warning("could not reload object %r: %s", spec, e)
        return None
    if object_hash(obj) != manifest["inputs"]["object_hash"]:
        raise InputError(f"object {spec!r} changed since the scene was built; rebuild the scene",
                         source)
    return obj
