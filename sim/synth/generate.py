"""Procedural hand–object interaction sequences with rendered egocentric images.

`generate_sequence` (pure: numpy + JAX, no I/O) builds one sequence: the object rests on a table
with a random yaw and articulates along a smooth curve within `arti_range`; one or two hands
approach, touch, press, hold and release it with one of the touch types of EgoPHI's real-world
capture (single-finger press, two-finger pinch, multi-finger grip, full grasp, bimanual). Only
the press keyframe of each hand is optimized against the surface (`egophi.sim.synth.grasp_optimize`); the other
frames interpolate between it and an open approach pose (translation and finger DOFs, with a
small press/relax modulation while holding), and the hand is carried rigidly with the object
part it touches while that part articulates. A head-mounted camera is drawn behind and above the
hands (`egophi.sim.core.camera`).

Sequence files are in the WORLD frame (table top z = 0, +z up) with per-frame `world2cam`
(OpenCV), `K` and `image_size`, as DESIGN.md allows; camera-frame vertices are
`core.camera.transform_points(world2cam[f], verts[f])`.

`render_frames` renders a generated sequence (`egophi.sim.synth.render`); `egophi.sim.synth.jobs`
drives a whole dataset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from egophi.sim.core.camera import (
    EgoCameraRanges,
    intrinsics,
    project,
    sample_egocentric_camera,
    transform_points,
)
from egophi.sim.formats.sequence import SIDES
from egophi.sim.synth import grasp_optimize as grasp
from egophi.sim.synth import grasp_plan, hand_rig
from egophi.sim.synth.motion import GRAVITY, MOTIONS, TABLE_PLANE, choose_motion, object_motion

TOUCH_TYPES = ("press", "pinch", "multi", "grasp", "bimanual")


@dataclass(frozen=True)
class SynthConfig:
    """Generator settings (one per dataset; saved in `dataset.json`).

    Attributes:
      frames: frames per sequence.
      image_size: (W, H) of the stored images, pixels.
      focal: focal length in pixels (None: from `hfov_deg`).
      hfov_deg: horizontal field of view, degrees, when `focal` is None.
      touch_types: touch types drawn uniformly per sequence (subset of TOUCH_TYPES).
      max_depth: upper bound of the pads' target penetration, metres (drawn from [0, max_depth]).
      iters: Adam iterations per keyframe optimization.
      attempts: plans tried per hand before falling back to a press.
      camera: head-camera pose ranges.
      jpeg_quality: JPEG quality of the stored images.
      fps: frame rate of the sequences, Hz (written as the sequence key `fps`).
      motions: object motions drawn per sequence (`egophi.sim.synth.motion.MOTIONS`).
    """

    frames: int = 32
    image_size: tuple[int, int] = (224, 224)
    focal: float | None = None
    hfov_deg: float = 65.0
    touch_types: tuple[str, ...] = TOUCH_TYPES
    max_depth: float = 0.004
    iters: int = 200
    attempts: int = 2
    camera: EgoCameraRanges = EgoCameraRanges()
    jpeg_quality: int = 92
    fps: float = 30.0
    motions: tuple[str, ...] = MOTIONS

    def __post_init__(self):
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if min(self.image_size) < 16:
            raise ValueError(f"image_size must be at least 16x16, got {self.image_size}")
        bad = [t for t in self.touch_types if t not in TOUCH_TYPES]
        if bad or not self.touch_types:
            raise ValueError(f"unknown touch type(s) {bad} (choose from {TOUCH_TYPES})")
        bad = [m for m in self.motions if m not in MOTIONS]
        if bad or not self.motions:
            raise ValueError(f"unknown motion(s) {bad} (choose from {MOTIONS})")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")

    @property
    def K(self) -> np.ndarray:
        """(3,3) intrinsics of the stored images."""
        return intrinsics(self.image_size, focal=self.focal, hfov_deg=self.hfov_deg)


@dataclass(frozen=True)
class HandTrack:
    """What one hand does in a sequence.

    Attributes:
      kind: grasp kind ("press", "pinch", "multi", "grasp").
      part: object part touched.
      depth: target pad penetration of the press keyframe, metres.
      anchor_error: (6,) pad-to-target distance after optimization, metres.
      touch: normalized time at which the press keyframe is reached.
      release: normalized time at which the release starts.
      approach: (F,) interpolation weight per frame (0 = approach pose, 1 = press keyframe).
    """

    kind: str
    part: int
    depth: float
    anchor_error: np.ndarray
    touch: float
    release: float
    approach: np.ndarray


@dataclass(frozen=True)
class SynthSequence:
    """One generated sequence before rendering.

    Attributes:
      sequence: `egophi.sim.formats.sequence.Sequence` (world frame, with K, image_size, world2cam).
      touch_type: one of TOUCH_TYPES.
      tracks: side -> HandTrack for the hands that take part.
      style: `synth.render.RenderStyle` of the sequence.
      motion: object motion (`synth.motion.MOTIONS`).
    """

    sequence: object
    touch_type: str
    tracks: dict[str, HandTrack]
    style: object
    motion: str = "static"

    def summary(self) -> dict:
        """JSON-ready description (touch type, per-hand kind, depth, anchor error)."""
        return {"touch_type": self.touch_type, "motion": self.motion,
                "hands": {s: {"kind": t.kind, "part": t.part, "depth_mm": round(1e3 * t.depth, 3),
                              "anchor_error_mm": round(1e3 * float(t.anchor_error.max()), 3)}
                          for s, t in self.tracks.items()}}


@dataclass
class HandSet:
    """The hand models of a dataset and their rigs (built once, reused by every sequence)."""

    models: dict
    rigs: dict = field(default_factory=dict)

    def __post_init__(self):
        for side, model in self.models.items():
            self.rigs.setdefault(side, hand_rig.build_rig(model))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def approach_schedule(rng: np.random.Generator, s: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Approach weight per normalized time s (F,): 0 → 1 (touch/press), hold, → 0 (release).

    Returns:
      (weight (F,), touch time, release time).
    """
    ramp = rng.uniform(0.08, 0.16)
    touch = rng.uniform(0.06, 0.22)
    release = rng.uniform(0.8, 0.94)
    lam = _smoothstep((s - (touch - ramp)) / ramp)
    # While holding, relax and press again a little (force varies, contact mostly kept).
    wobble = rng.uniform(0.0, 0.025) * (0.5 - 0.5 * np.cos(2 * math.pi * rng.uniform(0.8, 2.0) * (s - touch)))
    lam = np.where(s >= touch, 1.0 - wobble, lam)
    lam = np.where(s > release, lam * (1.0 - _smoothstep((s - release) / ramp)), lam)
    return lam, float(touch), float(release)


def articulation_curve(rng: np.random.Generator, arti_range: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Smooth articulation angles (F,) within `arti_range`, moving while the hands hold."""
    lo, hi = float(arti_range[0]), float(arti_range[1])
    if hi - lo < 1e-6:
        return np.full(len(s), lo)
    a0 = rng.uniform(lo, lo + 0.6 * (hi - lo))
    a1 = rng.uniform(a0, hi) if rng.random() < 0.7 else rng.uniform(lo, a0)
    s0, s1 = rng.uniform(0.2, 0.45), rng.uniform(0.6, 0.85)
    return a0 + (a1 - a0) * _smoothstep((s - s0) / (s1 - s0))


def _pick_kinds(rng: np.random.Generator, touch_type: str) -> dict[str, str]:
    if touch_type == "bimanual":
        return {side: str(rng.choice(grasp_plan.KINDS)) for side in SIDES}
    side = "right" if rng.random() < 0.7 else "left"
    return {side: touch_type}


def _hand_verts(model, rig, global_orient, transl, q) -> np.ndarray:
    """(F,V,3) vertices for per-frame transl (F,3) and DOFs q (F,Q)."""
    n = len(transl)
    pose = grasp.model_pose(model, rig.pose(q))
    return model.forward(np.repeat(global_orient[None], n, 0), pose, transl=transl).vertices


# Accepted pad-to-target distance per grasp kind, metres (the palm of a full grasp rarely sits
# flush while the fingers wrap; fingertips of a press do).
_ANCHOR_TOLERANCE = {"press": 0.006, "pinch": 0.010, "multi": 0.012, "grasp": 0.004}


def _plan_error(plan, result) -> float:
    """How far a result is from its plan, metres: the worst anchored pad, or for a full grasp
    the third-closest fingertip gap; plus any penetration beyond the planned depth."""
    if plan.kind == "grasp":
        error = float(np.sort(np.maximum(result.pad_gap[:5], 0.0))[2])
    else:
        error = float(result.anchor_error.max())
    return error + max(0.0, result.max_depth - plan.depth - 0.002)


def _optimize_hand(rng, model, rig, samples, kind, facing, part, avoid, config):
    """Plan + optimize one hand, retrying other targets; returns (plan, result) or None.

    The requested kind is kept when one of `config.attempts` plans reaches its targets within
    twice the kind's tolerance (the best one is used); otherwise the hand falls back to a press.
    """
    best = None
    for k in [kind] * config.attempts + ["press"] * 2:
        if best is not None and k != kind and best[0].kind == kind \
                and best[2] < 2 * _ANCHOR_TOLERANCE[kind]:
            break
        plan = grasp_plan.plan_grasp(rng, rig, samples, k, facing, part=part, avoid=avoid,
                                max_depth=config.max_depth)
        if plan is None:
            continue
        result = grasp.optimize_grasp(model, rig, plan, samples, iters=config.iters)
        error = _plan_error(plan, result)
        if best is None or error / _ANCHOR_TOLERANCE[k] < best[2] / _ANCHOR_TOLERANCE[best[0].kind]:
            best = (plan, result, error)
        if error < _ANCHOR_TOLERANCE[k]:
            break
    return None if best is None else best[:2]


def _back_off(verts: np.ndarray, object_verts: np.ndarray, faces: np.ndarray,
              direction: np.ndarray, limit: float, max_shift: float = 0.03) -> np.ndarray:
    """Translate a hand along `direction` until no vertex is deeper than `limit`.

    Depth is the exact signed distance to the posed object mesh (`physics.reference.reference_query`).
    The shift is capped at `max_shift` metres.
    """
    from egophi.sim.physics.reference import reference_query

    shift = 0.0
    for _ in range(10):
        query = reference_query(verts, object_verts, faces, max_dist=0.0)
        i = int(np.argmin(query.dist))
        depth = -float(query.dist[i])
        if not depth > limit or shift >= max_shift:
            break
        # Out along the deepest vertex's surface normal, biased to the retreat direction (pure
        # retreat can run nearly parallel to the penetrated face).
        step_dir = query.normal[i] + 0.5 * direction
        step_dir = step_dir / max(np.linalg.norm(step_dir), 1e-9)
        step = min(depth - limit + 0.0003, max_shift - shift)
        verts = verts + step_dir * step
        shift += step
    # Still too deep (e.g. open fingers on both sides of a thin part): withdraw along the
    # retreat direction until clear; this only happens away from the press keyframe.
    for _ in range(20):
        if not -float(reference_query(verts, object_verts, faces, max_dist=0.0).dist.min()) > limit:
            break
        verts = verts + 0.005 * direction
    return verts


def generate_sequence(rng: np.random.Generator, obj, hands: HandSet, config: SynthConfig,
                      name: str = "", touch_type: str | None = None) -> SynthSequence:
    """Generate one interaction sequence (no rendering, no I/O).

    Args:
      rng: random generator (one per sequence makes a dataset reproducible and resumable).
      obj: `ArticulatedObject`.
      hands: the dataset's hand models (both sides).
      config: generator settings.
      name: sequence name.
      touch_type: force a touch type (default: drawn from `config.touch_types`).

    Returns:
      SynthSequence.
    """
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.synth.render import random_style

    F = config.frames
    s = np.linspace(0.0, 1.0, F) if F > 1 else np.array([0.5])
    yaw = rng.uniform(-math.pi, math.pi)
    rot = np.tile([0.0, 0.0, yaw], (F, 1))
    trans = np.zeros((F, 3))
    arti = articulation_curve(rng, obj.arti_range, s)
    azim = rng.uniform(-math.pi, math.pi)
    facing = np.array([math.cos(azim), math.sin(azim), 0.0])

    touch_type = touch_type or str(rng.choice(config.touch_types))
    kinds = _pick_kinds(rng, touch_type)
    rot, trans = object_motion(rng, "static", s, config.fps, yaw)  # at rest until the hold
    tracks, verts, valid, pending = {}, {}, {}, {}
    avoid = None
    for side in SIDES:
        model, rig = hands.models[side], hands.rigs[side]
        if side not in kinds:
            rest = model.forward(np.zeros((1, 3)), grasp.model_pose(model, rig.pose(rig.preset("open"))[None]),
                                 transl=np.array([[0.0, 0.0, -1.0]])).vertices[0]
            verts[side] = np.repeat(rest[None], F, 0)  # far below the table, marked invalid
            valid[side] = np.zeros(F, bool)
            continue
        lam, touch, release = approach_schedule(rng, s)
        ref = int(np.argmin(np.abs(s - touch)))
        posed = obj.pose(arti[ref:ref + 1], rot[ref:ref + 1], trans[ref:ref + 1])[0]
        samples = grasp_plan.sample_surface(rng, posed, obj.faces, obj.face_parts)
        want_part = None
        if obj.num_parts > 1:
            if touch_type == "bimanual":
                want_part = 1 if side == "right" else 0
            elif rng.random() < 0.6:
                want_part = 1
        found = _optimize_hand(rng, model, rig, samples, kinds[side], facing, want_part, avoid, config)
        if found is None:
            from egophi.sim.core.errors import InputError

            raise InputError(f"object {obj.name!r} offers no reachable contact targets", obj.source)
        plan, res = found
        avoid = plan.targets[plan.anchor > 0].mean(0) if plan.anchor.any() else plan.targets[hand_rig.PALM]
        press = _hand_verts(model, rig, res.global_orient, res.transl[None], res.q[None])[0]
        press = _back_off(press, posed, obj.faces, plan.retreat, plan.depth + 0.001)
        shift = press.mean(0) - _hand_verts(model, rig, res.global_orient, res.transl[None], res.q[None])[0].mean(0)
        distance = rng.uniform(0.04, 0.08)
        transl = (res.transl + shift)[None] + (1.0 - lam)[:, None] * distance * plan.retreat
        q_open = rig.preset("open")
        q = q_open[None] + lam[:, None] * (res.q - q_open)[None]
        pending[side] = (plan, ref, _hand_verts(model, rig, res.global_orient, transl, q))
        tracks[side] = HandTrack(plan.kind, plan.part, plan.depth, res.anchor_error, touch, release, lam)

    # The motion depends on the grasps actually reached (a plan may fall back to a press).
    motion = "static" if config.motions == ("static",) else choose_motion(
        rng, config.motions, {sd: t.kind for sd, t in tracks.items()})
    rot, trans = object_motion(rng, motion, s, config.fps, yaw)
    part_tf = obj.part_transforms(arti, rot, trans)  # (F,P,4,4)
    object_frames = obj.pose(arti, rot, trans)
    for side, (plan, ref, v) in pending.items():
        # Carry the hand with the touched part: world <- part(t) <- part(t_ref) <- world.
        carry = part_tf[:, plan.part] @ np.linalg.inv(part_tf[ref, plan.part])[None]
        v = transform_points(carry, v)
        # The other part moves relative to the carried hand: keep every frame within bounds.
        for f in range(F):
            v[f] = _back_off(v[f], object_frames[f], obj.faces, carry[f, :3, :3] @ plan.retreat,
                             config.max_depth + 0.0005)
        verts[side] = v
        valid[side] = np.ones(F, bool)

    K = config.K
    centre = obj.pose(arti[:1], rot[:1], trans[:1])[0].mean(0)
    active = [verts[sd][valid[sd]].reshape(-1, 3) for sd in SIDES if valid[sd].any()]
    hand_centre = np.concatenate(active).mean(0) if active else centre
    hand_points = np.concatenate(active) if active else np.zeros((0, 3))
    world2cam = _camera_track(rng, 0.6 * centre + 0.4 * hand_centre, azim, config, K,
                              obj.pose(arti, rot, trans), hand_points, F)
    seq = Sequence(object=obj.name, object_arti=arti, object_rot=rot, object_trans=trans,
                   left_verts=verts["left"], right_verts=verts["right"],
                   left_faces=np.asarray(hands.models["left"].faces, np.int64),
                   right_faces=np.asarray(hands.models["right"].faces, np.int64),
                   left_valid=valid["left"], right_valid=valid["right"], K=K,
                   image_size=np.asarray(config.image_size, np.int64), world2cam=world2cam,
                   fps=float(config.fps), gravity=np.array(GRAVITY),
                   support_plane=np.array(TABLE_PLANE), name=name)
    return SynthSequence(seq, touch_type, tracks, random_style(rng, obj.num_parts), motion)


def _camera_track(rng, target, azim, config, K, object_verts, hand_verts, F) -> np.ndarray:
    """Per-frame world2cam: a head pose with small smooth motion, object and hands in view.

    Draws head poses until the object projects inside the image and no hand comes closer than
    15 cm to the lens; the distance grows with the object's size so large objects fit.
    """
    w, h = config.image_size
    radius = float(np.linalg.norm(object_verts[0] - object_verts[0].mean(0), axis=1).max())
    hands = hand_verts[:: max(1, len(hand_verts) // 2000)] if len(hand_verts) else np.zeros((0, 3))
    best, best_score = None, -np.inf
    for _ in range(16):
        w2c = sample_egocentric_camera(rng, target, azim, config.camera,
                                       extra_distance=0.8 * max(0.0, radius - 0.06))
        uv = project(transform_points(w2c, object_verts[0]), K)
        inside = ((uv[:, 0] > 0) & (uv[:, 0] < w - 1) & (uv[:, 1] > 0) & (uv[:, 1] < h - 1)).mean()
        near = transform_points(w2c, hands)[:, 2].min() if len(hands) else 1.0
        score = inside - 2.0 * max(0.0, 0.15 - near) / 0.15
        if score > best_score:
            best, best_score = w2c, score
        if inside > 0.97 and near >= 0.15:
            break
    phase = rng.uniform(0, 2 * math.pi, 3)
    t = np.linspace(0, 1, F)
    out = np.repeat(best[None], F, 0)
    for f in range(F):
        sway = 0.008 * np.sin(2 * math.pi * 0.7 * t[f] + phase)  # head motion, ±8 mm (world)
        out[f, :3, 3] = best[:3, 3] - best[:3, :3] @ sway
    return out


def render_frames(synth: SynthSequence, obj, progress: bool = False):
    """Render every frame of a generated sequence.

    Yields:
      (frame index, `synth.render.RenderOutput`).
    """
    from tqdm import tqdm

    from egophi.sim.synth.render import FrameRenderer, split_parts

    seq = synth.sequence
    pv, pf = split_parts(obj.verts, obj.faces, obj.face_parts, obj.num_parts)
    faces = {"left": seq.left_faces, "right": seq.right_faces}
    nverts = {"left": seq.left_verts.shape[1], "right": seq.right_verts.shape[1]}
    tf = obj.part_transforms(seq.object_arti, seq.object_rot, seq.object_trans)
    with FrameRenderer.create(pv, pf, faces, nverts, seq.K, tuple(seq.image_size), synth.style) as r:
        for f in tqdm(range(seq.num_frames), disable=not progress, leave=False, desc="render"):
            hands = {side: (getattr(seq, f"{side}_verts")[f] if getattr(seq, f"{side}_valid")[f] else None)
                     for side in SIDES}
            yield f, r.render(tf[f], hands, seq.world2cam[f])


# ------------------------------------------------------------------------- dataset writing
