"""A culled scene labels only sequences that stay within what its culling kept.

`build-scene --sequence A` drops hand vertices and convex pieces that never come within the
sphere radius of each other in A's frames (`scene.cull.cull_vertices`). Those labels are exact
for A, but a sequence B whose hands reach a dropped vertex or piece would silently get too few contacts
(labelling box_lid_0001 with a scene culled for box_lid_0000 gave 0 contacts where the
reference finds 112). Before any backend runs, `scene_for_sequence` therefore checks B:

1. Scenes built without culling, and the sequences a scene was culled for (manifest
   `culling.sequences`: name + content hash), pass at once.
2. Any other sequence gets the culling test itself (`scene.cull.near_pieces`, the bounding box
   and bounding sphere of every piece, kept or not, recorded in the manifest): if every (vertex,
   piece) pair that comes within the sphere radius in some valid frame has both its vertex and
   its piece in the scene, the scene covers B and its labels are the unculled scene's (the
   argument that makes culling exact). The test is conservative: it may ask for a re-cull that
   was not needed, never the other way round.
3. Otherwise the scene is re-culled for B (same object, contact and decomposition parameters,
   sphere radius and MJX settings; decompositions come from the cache), written once to
   `<scene>/recull/<sequence>-<hash>/` and reused from there, with one log line saying so; or,
   with `recull=False`, a one-line `InputError`.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import SIDES
from egophi.sim.scene.config import SceneConfig
from egophi.sim.scene.decompose import DecompositionSettings

log = logging.getLogger(__name__)

RECULL_DIR = "recull"


@dataclasses.dataclass(frozen=True)
class Coverage:
    """What a sequence reaches that a culled scene dropped.

    Attributes:
      dropped_verts: side -> number of hand vertices outside the kept set that come within the
        sphere radius of a piece in some valid frame.
      dropped_pieces: number of pieces outside the scene that some hand vertex comes near.
      checked: False when the manifest lacks piece bounds (scene built before they were
        recorded): coverage unknown, treated as not covered.
    """

    dropped_verts: dict
    dropped_pieces: int
    checked: bool = True

    @property
    def covered(self) -> bool:
        return self.checked and self.dropped_pieces == 0 and not any(self.dropped_verts.values())

    def describe(self) -> str:
        if not self.checked:
            return "the scene records no piece bounds to check it against"
        parts = [f"{n} {side}-hand vertices" for side, n in self.dropped_verts.items() if n]
        if self.dropped_pieces:
            parts.append(f"{self.dropped_pieces} convex pieces")
        return "it comes within the contact zone of " + " and ".join(parts) + " the scene dropped"


def _piece_bounds(manifest: dict):
    """(part (Q,), box lo (Q,3), box hi (Q,3), centre (Q,3), radius (Q,), kept (Q,)) or None."""
    pieces = manifest.get("pieces") or []
    if not pieces or any("bounds_m" not in pc for pc in pieces):
        return None
    b = [pc["bounds_m"] for pc in pieces]
    return (np.array([pc["part"] for pc in pieces], np.int64),
            np.array([x["box_lo"] for x in b], np.float64),
            np.array([x["box_hi"] for x in b], np.float64),
            np.array([x["sphere_centre"] for x in b], np.float64),
            np.array([x["sphere_radius"] for x in b], np.float64),
            np.array([bool(pc["kept"]) for pc in pieces]))


def coverage(seq, scene) -> Coverage:
    """Whether `seq` stays within the hand vertices and pieces that `scene` kept.

    Args:
      seq: the sequence to label.
      scene: a loaded `Scene` whose `object` is set.

    Returns:
      The `Coverage`.
    """
    from egophi.sim.label.inputs import hand_inputs, object_pose_inputs
    from egophi.sim.scene.cull import near_pieces

    bounds = _piece_bounds(scene.manifest)
    if bounds is None or scene.object is None:
        return Coverage({s: 0 for s in SIDES}, 0, checked=False)
    part, lo, hi, centre, radius, kept_piece = bounds
    T = np.asarray(scene.object.part_transforms(*object_pose_inputs(seq)), np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    reach = float(scene.sphere_radius or scene.params.delta)
    dropped_verts, piece_reached = {}, np.zeros(len(part), bool)
    for side in SIDES:
        verts, _, valid = hand_inputs(seq, side)
        if verts is None or not valid.any():
            dropped_verts[side] = 0
            continue
        near = near_pieces(verts, valid, R, t, part, lo, hi, centre, radius, reach)  # (V, Q)
        kept = np.zeros(verts.shape[1], bool)
        kept[np.asarray(scene.kept_verts.get(side, []), np.int64)] = True
        dropped_verts[side] = int((near.any(1) & ~kept).sum())
        piece_reached |= near.any(0)
    return Coverage(dropped_verts, int((piece_reached & ~kept_piece).sum()))


def _culled_for(manifest: dict) -> list[dict]:
    culling = manifest.get("culling") or {}
    records = list(culling.get("sequences") or [])
    legacy = (manifest.get("inputs") or {}).get("sequence_hash")
    if legacy and not records:
        records.append({"name": Path((manifest.get("inputs") or {}).get("sequence_path")
                                     or "?").stem, "sha256": legacy})
    return records


def _names(records: list[dict]) -> str:
    return ", ".join(str(r.get("name") or r["sha256"][:12]) for r in records) or "another sequence"


def scene_for_sequence(seq, scene, recull: bool = True, progress: bool = False):
    """The scene to label `seq` with: `scene` itself when it covers `seq`, else a re-culled one.

    Args:
      seq: the sequence to label.
      scene: the loaded `Scene`.
      recull: re-cull (and cache) when `seq` is not covered; False: raise instead.
      progress: progress bar of a rebuild.

    Returns:
      `scene`, or the scene re-culled for `seq` (cached under `<scene>/recull/`).

    Raises:
      InputError: `seq` is not covered and `recull` is False (one line: what to do instead).
    """
    from egophi.sim.scene.model import sequence_hash

    manifest = scene.manifest or {}
    if not (manifest.get("culling") or {}).get("enabled"):
        return scene
    records = _culled_for(manifest)
    digest = sequence_hash(seq)
    if any(r.get("sha256") == digest for r in records):
        return scene
    cov = coverage(seq, scene)
    name = Path(getattr(seq, "path", None) or "sequence").stem
    if cov.covered:
        log.debug("scene %s (culled for %s) covers %s", scene.root, _names(records), name)
        return scene
    what = f"scene {scene.root} was culled for {_names(records)}, not {name}: {cov.describe()}"
    if not recull:
        raise InputError(f"{what}; build a scene for it (build-scene --sequence) or without "
                         "culling (--no-cull)", getattr(seq, "path", None))
    return _recull(seq, scene, name, digest, what, progress)


def _recull(seq, scene, name: str, digest: str, what: str, progress: bool):
    """Build (or reuse) the scene re-culled for `seq` with `scene`'s settings."""
    from egophi.sim.scene.build import build_scene
    from egophi.sim.scene.model import load_scene

    out = Path(scene.root) / RECULL_DIR / f"{name}-{digest[:12]}"
    if (out / "manifest.json").is_file():
        try:
            cached = load_scene(out)
            if any(r.get("sha256") == digest for r in _culled_for(cached.manifest)):
                log.info("%s; using the scene re-culled for it (cached): %s", what, out)
                return cached
        except InputError:
            pass  # stale or broken: build it again
    log.info("%s; re-culling it for this sequence (cached for later runs): %s", what, out)
    return build_scene(scene.object, out, sequence=seq, config=rebuild_config(scene),
                       progress=progress)


def rebuild_config(scene) -> SceneConfig:
    """The `SceneConfig` that reproduces `scene`'s settings (with culling on)."""
    m = scene.manifest
    dec, mjx = m.get("decomposition", {}), m.get("mjx", {})
    return SceneConfig(contact=scene.params,
                       decomposition=DecompositionSettings(**dec["settings"]),
                       broad_pad=float(m["params"]["broad_pad_m"]),
                       max_pairs=mjx.get("max_geom_pairs"),
                       max_contacts=mjx.get("max_contact_points"),
                       pair_mode=mjx.get("pair_mode", "explicit"),
                       cache_dir=dec.get("cache_dir"),
                       # the original build accepted these part meshes already
                       require_closed=bool(dec.get("require_closed", False)), cull=True)
