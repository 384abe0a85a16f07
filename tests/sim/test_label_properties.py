"""Property and metamorphic tests of the label law (DESIGN.md, "Label definition", "Stability").

Seeded generators over the built-in objects, the mesh zoo and random meshes; probe "hands" are
points on and around the posed surface (inside up to 1 cm, outside up to the zone edge) on an
icosphere's topology. Each test states the property it tries to break:
- a rigid motion of the whole scene moves the labels with it (forces rotate, masks equal);
- a mirror of the scene that swaps the hands swaps (and mirrors) their labels;
- away from the law's thresholds, a 1e-9 m step moves a hand force by at most k |dx| C_i and an
  object reaction by at most the sum of its hand vertices' k |dx| (C_i + 2 (delta - s_i) / h_i);
- degenerate inputs (duplicate vertices, zero-area and sliver faces, 1e-4 and 1e3 m scales, a
  hand entirely inside) give exact, finite labels, or a one-line InputError;
- the `mjx` labels are bitwise the same whatever the batch size or chunking of the sequence.
Small sizes run by default (a few seconds each); `-m slow` runs more objects and probes.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from egophi.sim.geometry.mesh_check import analyze_object
from egophi.sim.objects.load import list_builtin_objects, load_object
from egophi.sim.objects.model import ArticulatedObject
from egophi.sim.objects.zoo import zoo_object
from egophi.sim.physics.contact import (
    ContactParams,
    penalty_forces,
    reference_labels,
    spread_reaction,
)
from egophi.sim.physics.reference import reference_query
from egophi.sim.physics.surface_query import FEATURE_EPS, mesh_pseudonormals

PARAMS = ContactParams()
K, DELTA, TAU = PARAMS.spring_constant, PARAMS.delta, PARAMS.tau
STEP = 1e-9  # m
REL = 1e-5  # relative tolerance of the metamorphic tests (float32 labels)
ICO = trimesh.creation.icosphere(subdivisions=1)  # 42 vertices, one blob of a probe hand
BLOBS = 4
HAND_FACES = np.concatenate([np.asarray(ICO.faces, np.int64) + i * len(ICO.vertices)
                             for i in range(BLOBS)])
N_PROBES = BLOBS * len(ICO.vertices)

DEFAULT_ZOO = ("cad_link", "thin_plate", "two_shells", "open_cup")
SLOW_ZOO = DEFAULT_ZOO + ("mixed_box", "mixed_box_tjunction", "self_intersecting",
                          "concave_handle", "cad_rod")


def random_mesh(seed: int) -> ArticulatedObject:
    """A random closed mesh ~10 cm: the convex hull of random points (even seeds) or a
    radially displaced icosphere (odd seeds, concave)."""
    rng = np.random.default_rng(seed)
    if seed % 2 == 0:
        hull = trimesh.convex.convex_hull(rng.normal(0, 0.04, (40, 3)))
        verts, faces = np.asarray(hull.vertices), np.asarray(hull.faces)
    else:
        ico = trimesh.creation.icosphere(subdivisions=2)
        v = np.asarray(ico.vertices)
        verts = v * (0.05 * (1 + 0.3 * rng.uniform(-1, 1, (len(v), 1))))
        faces = np.asarray(ico.faces)
    verts = np.asarray(verts, np.float64)
    return ArticulatedObject(name=f"random{seed}", verts=verts, faces=np.asarray(faces, np.int64),
                             parts=np.zeros(len(verts), np.int64), axis=(0.0, 0.0, 1.0),
                             pivot=(0.0, 0.0, 0.0), arti_range=(0.0, 0.0), mass=0.3,
                             source=f"random:{seed}")


def objects(slow: bool) -> list[str]:
    builtins = list_builtin_objects() if slow else ["box_lid", "cube", "scissors"]
    zoo = SLOW_ZOO if slow else DEFAULT_ZOO
    rand = range(6) if slow else range(2)
    return [f"builtin:{n}" for n in builtins] + [f"zoo:{n}" for n in zoo] + \
        [f"random:{s}" for s in rand]


def get_object(spec: str) -> ArticulatedObject:
    kind, name = spec.split(":", 1)
    if kind == "builtin":
        return load_object(name)
    if kind == "zoo":
        return zoo_object(name)
    return random_mesh(int(name))


def posed_object(obj, rng) -> np.ndarray:
    """(V, 3) the object at a random articulation (in its range), in the template frame."""
    lo, hi = obj.arti_range
    arti = rng.uniform(lo, lo + 0.6 * (hi - lo), 1)
    return np.asarray(obj.pose(arti, np.zeros((1, 3)), np.zeros((1, 3))), np.float64)[0]


def probes(rng, verts, faces, n=N_PROBES) -> np.ndarray:
    """Points on and around the surface: face points offset along the face normal by
    -10..+19 mm, and points uniform in the box grown by delta."""
    pseudo = mesh_pseudonormals(verts, faces)
    good = np.flatnonzero(np.linalg.norm(pseudo.face, axis=1) > 0)
    t = good[rng.integers(len(good), size=n)]
    w = rng.dirichlet(np.ones(3), size=n)
    surf = np.einsum("ni,nij->nj", w, verts[faces[t]])
    off = surf + pseudo.face[t] * rng.uniform(-0.010, 0.019, (n, 1))
    lo, hi = verts.min(0) - DELTA, verts.max(0) + DELTA
    vol = rng.uniform(lo, hi, (n, 3))
    return np.where(rng.random((n, 1)) < 0.75, off, vol)


def blob_hand(rng, verts, faces) -> np.ndarray:
    """(N_PROBES, 3) a closed probe hand: BLOBS ellipsoids (4-12 mm) centred on random surface
    points moved along the normal by -8..+8 mm (inside up to ~2 cm, outside to ~2 cm)."""
    from scipy.spatial.transform import Rotation

    pseudo = mesh_pseudonormals(verts, faces)
    good = np.flatnonzero(np.linalg.norm(pseudo.face, axis=1) > 0)
    out = []
    for _ in range(BLOBS):
        t = good[rng.integers(len(good))]
        centre = verts[faces[t]].mean(0) + pseudo.face[t] * rng.uniform(-0.008, 0.008)
        shape = np.asarray(ICO.vertices) * rng.uniform(0.004, 0.012, 3)
        out.append(shape @ Rotation.random(random_state=rng).as_matrix().T + centre)
    return np.concatenate(out)


def labels_of(obj, posed, left, right, faces=None):
    """`reference_labels` of one frame (the `reference` backend's maths)."""
    faces = np.asarray(obj.faces if faces is None else faces, np.int64)
    hands = {"left": (left[None], HAND_FACES, None), "right": (right[None], HAND_FACES, None)}
    return reference_labels(hands, posed[None], faces, PARAMS, sign_rule=analyze_object(obj).rule,
                            face_rank=obj.face_parts)


def scene_case(spec: str, seed: int):
    obj = get_object(spec)
    rng = np.random.default_rng(seed)
    posed = posed_object(obj, rng)
    return obj, posed, blob_hand(rng, posed, obj.faces), blob_hand(rng, posed, obj.faces), rng


def assert_close(got, want, what: str):
    scale = max(float(np.abs(want).max()), 1e-30)
    err = float(np.abs(got.astype(np.float64) - want.astype(np.float64)).max())
    assert err <= REL * scale, f"{what}: off by {err:.3g} (scale {scale:.3g})"


def check_rigid_motion(spec: str, seed: int):
    from scipy.spatial.transform import Rotation

    obj, posed, left, right, rng = scene_case(spec, seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(0, 0.5, 3)
    move = lambda x: x @ R.T + t  # noqa: E731
    a = labels_of(obj, posed, left, right)
    b = labels_of(obj, move(posed), move(left), move(right))
    assert sum(a[f"{s}_contact"].sum() for s in ("left", "right")) > 10, spec
    for key in ("left_contact", "right_contact", "object_contact"):
        np.testing.assert_array_equal(b[key], a[key], err_msg=f"{spec} {key}")
    for key in ("left_force", "right_force", "object_force"):
        assert_close(b[key], a[key] @ R.T, f"{spec} {key}")
    for key in ("left_dist", "right_dist"):
        np.testing.assert_array_equal(np.isfinite(b[key]), np.isfinite(a[key]))
        fin = np.isfinite(a[key])
        np.testing.assert_allclose(b[key][fin], a[key][fin], atol=1e-7, err_msg=spec)


def check_mirror(spec: str, seed: int):
    """Reflect x (faces reversed, so outward stays outward); the left hand becomes the right."""
    obj, posed, left, right, _ = scene_case(spec, seed)
    M = np.diag([-1.0, 1.0, 1.0])
    a = labels_of(obj, posed, left, right)
    flipped = np.asarray(obj.faces)[:, ::-1]
    hands = {"left": ((right @ M)[None], HAND_FACES[:, ::-1], None),
             "right": ((left @ M)[None], HAND_FACES[:, ::-1], None)}
    b = reference_labels(hands, (posed @ M)[None], flipped, PARAMS,
                         sign_rule=analyze_object(obj).rule, face_rank=obj.face_parts)
    for mine, other in (("left", "right"), ("right", "left")):
        np.testing.assert_array_equal(b[f"{mine}_contact"], a[f"{other}_contact"], err_msg=spec)
        assert_close(b[f"{mine}_force"], a[f"{other}_force"] @ M, f"{spec} {mine}_force")
    np.testing.assert_array_equal(b["object_contact"], a["object_contact"], err_msg=spec)
    assert_close(b["object_force"], a["object_force"] @ M, f"{spec} object_force")


def law64(obj, posed, pts):
    """Float64 hand forces, object forces and the query of the label law at points."""
    faces = np.asarray(obj.faces, np.int64)
    q = reference_query(pts, posed, faces, max_dist=DELTA, sign_rule=analyze_object(obj).rule,
                        face_rank=obj.face_parts)
    force, contact, _ = penalty_forces(q.dist, q.normal, np.ones(len(pts), bool), PARAMS)
    obj_force = spread_reaction(force[None], q.face[None], q.bary[None], faces, len(posed))[0]
    return force, contact, obj_force, q


def stability_constants(obj, posed, q, contact):
    """Per hand vertex: C_i of DESIGN.md ("Stability") and the object-side term 2 (delta-s)/h."""
    s = np.where(contact, q.dist, 0.0)
    c = 1.0 + (DELTA - s) / np.maximum(np.abs(s), FEATURE_EPS)
    tri = posed[np.asarray(obj.faces)[np.maximum(q.face, 0)]]
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)
    area2 = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=-1)
    h = area2 / np.linalg.norm(e, axis=-1).max(axis=1)
    obj_term = 2.0 * (DELTA - s) / np.maximum(h, 1e-30)
    return np.where(contact, c, 0.0), np.where(contact, obj_term, 0.0)


def check_nanometre_step(spec: str, seed: int) -> float:
    """Returns the largest measured |delta f| / (k |dx|) over the hand forces."""
    obj, posed, _, _, rng = scene_case(spec, seed)
    left = probes(rng, posed, obj.faces, 400)
    d = rng.normal(size=left.shape)
    moved = left + STEP * d / np.linalg.norm(d, axis=1, keepdims=True)
    f0, c0, o0, q0 = law64(obj, posed, left)
    f1, c1, o1, q1 = law64(obj, posed, moved)
    # away from the thresholds: the mask's tau, the normal's FEATURE_EPS, a nearest-face switch
    keep = ((np.abs(q0.dist - TAU) > 1e-8) & (np.abs(np.abs(q0.dist) - FEATURE_EPS) > 1e-8)
            & (q0.face == q1.face) & (c0 == c1))
    assert keep.mean() > 0.95, f"{spec}: {int((~keep).sum())} probes at a threshold"
    assert c0[keep].sum() > 10
    ci, oterm = stability_constants(obj, posed, q0, c0 & keep)
    jump = np.linalg.norm(f1 - f0, axis=1)
    bound = K * STEP * ci + 1e-9
    assert np.all(jump[keep] <= bound[keep]), f"{spec}: hand force moved more than k |dx| C_i"
    interior = keep & c0 & np.all(q0.bary > 1e-3, axis=1) & (np.abs(q0.dist) > FEATURE_EPS)
    assert np.all(jump[interior] <= K * STEP * 1.0 + 1e-9), f"{spec}: face interior, C = 1"
    # object: each hand vertex's share goes to its triangle's corners
    skip = ~keep & (c0 | c1)
    if not skip.any():
        per = np.repeat((K * STEP * (ci + oterm))[:, None], 3, 1)
        corners = np.asarray(obj.faces)[np.maximum(q0.face, 0)]
        ob = np.bincount(corners.ravel(), weights=per.ravel(), minlength=len(posed)) + 1e-9
        ojump = np.linalg.norm(o1 - o0, axis=1)
        assert np.all(ojump <= ob), f"{spec}: an object reaction moved more than its bound"
    ratio = jump[keep & c0] / (K * STEP)
    return float(ratio.max())


CASES = objects(slow=False)
# Known limitation (DESIGN.md, "Coincident surfaces"): the tie rule is between parts; the
# T-junction seams of this zoo box are ties within one part (a big face's edge along many small
# faces' edges without shared vertices), where the receiving triangle follows rounding.
WITHIN_PART_TIES = pytest.mark.xfail(strict=True, reason="ties within one part follow rounding")
SLOW_CASES = [pytest.param(c, marks=WITHIN_PART_TIES) if c == "zoo:mixed_box_tjunction" else c
              for c in objects(slow=True) if c not in CASES]


@pytest.mark.parametrize("spec", CASES)
def test_rigid_motion_moves_the_labels(spec):
    check_rigid_motion(spec, seed=1)


@pytest.mark.parametrize("spec", CASES)
def test_mirror_swaps_the_hands_labels(spec):
    check_mirror(spec, seed=2)


@pytest.mark.parametrize("spec", CASES)
def test_a_nanometre_moves_forces_by_at_most_k_dx_c(spec):
    ratio = check_nanometre_step(spec, seed=3)
    assert ratio <= 2.0 + DELTA / FEATURE_EPS  # C of DESIGN.md
    print(f"{spec}: max |df| / (k |dx|) = {ratio:.4g}")


@pytest.mark.slow
@pytest.mark.parametrize("spec", SLOW_CASES)
@pytest.mark.parametrize("seed", [11, 13])
def test_properties_on_more_objects_and_seeds(spec, seed):
    check_rigid_motion(spec, seed)
    check_mirror(spec, seed + 100)
    check_nanometre_step(spec, seed + 200)


# --------------------------------------------------------------------------------------------
# Degenerate inputs


def box_mesh(size=0.1):
    b = trimesh.creation.box((size, size, size))
    return np.asarray(b.vertices, np.float64), np.asarray(b.faces, np.int64)


def rigid(verts, faces) -> ArticulatedObject:
    return ArticulatedObject(name="deg", verts=np.asarray(verts, np.float64),
                             faces=np.asarray(faces, np.int64),
                             parts=np.zeros(len(verts), np.int64), axis=(0.0, 0.0, 1.0),
                             pivot=(0.0, 0.0, 0.0), arti_range=(0.0, 0.0), mass=0.3, source="deg")


def all_finite(lab) -> bool:
    return all(np.isfinite(lab[k]).all() for k in ("left_force", "right_force", "object_force")) \
        and not any(np.isnan(lab[k]).any() for k in ("left_dist", "right_dist"))


def newton(lab) -> float:
    total = lab["object_force"].astype(np.float64).sum(1) + sum(
        lab[f"{s}_force"].astype(np.float64).sum(1) for s in ("left", "right"))
    return float(np.abs(total).max())


@pytest.fixture(scope="module")
def box_probes():
    verts, faces = box_mesh()
    rng = np.random.default_rng(5)
    return verts, faces, probes(rng, verts, faces), probes(rng, verts, faces)


def test_duplicate_vertices_change_nothing(box_probes):
    """Every vertex duplicated, the faces using the copies: same hand labels; the object's
    reactions land on the copies, summing to the same per position."""
    verts, faces, left, right = box_probes
    a = labels_of(rigid(verts, faces), verts, left, right)
    v2 = np.concatenate([verts, verts])
    f2 = faces + len(verts)
    b = labels_of(rigid(v2, f2), v2, left, right)
    for key in ("left_force", "right_force", "left_contact", "right_contact"):
        np.testing.assert_array_equal(b[key], a[key], err_msg=key)
    np.testing.assert_array_equal(b["object_force"][0, len(verts):], a["object_force"][0])
    assert not b["object_force"][0, :len(verts)].any()


def test_zero_area_and_sliver_faces_are_exact(box_probes):
    """Zero-area faces (repeated and collinear corners) are ignored; a face split off a 1e-12 m
    sliver gives the same hand labels; nothing is NaN; Newton's third law holds."""
    verts, faces, left, right = box_probes
    a = labels_of(rigid(verts, faces), verts, left, right)
    mid = 0.5 * (verts[faces[0, 0]] + verts[faces[0, 1]])
    v2 = np.concatenate([verts, mid[None]])
    m = len(verts)
    zero = np.array([[faces[0, 0], faces[0, 0], faces[0, 1]], [faces[0, 0], faces[0, 1], m]])
    f2 = np.concatenate([faces, zero])
    b = labels_of(rigid(v2, f2), v2, left, right)
    for key in ("left_force", "right_force", "left_contact", "right_contact", "left_dist"):
        np.testing.assert_array_equal(b[key], a[key], err_msg=key)
    # sliver: face 0 (a, b, c) becomes (a, b, x) + (x, b, c) with x 1e-12 m off edge a-c
    fa, fb, fc = faces[0]
    x = verts[fa] + 0.5 * (verts[fc] - verts[fa])
    x = x + 1e-12 * (verts[fb] - x) / np.linalg.norm(verts[fb] - x)
    v3 = np.concatenate([verts, x[None]])
    f3 = np.concatenate([[[fa, fb, m], [m, fb, fc], [fa, m, fc]], faces[1:]])
    c = labels_of(rigid(v3, f3), v3, left, right)
    assert all_finite(c)
    assert newton(c) <= 1e-3
    for key in ("left_force", "right_force"):
        np.testing.assert_allclose(c[key], a[key], atol=1e-3, err_msg=key)


@pytest.mark.parametrize("scale", [1e-4, 1e3])
def test_tiny_and_huge_scales_stay_finite(box_probes, scale):
    """The scene scaled by 1e-4 or 1e3 with delta, tau scaled and k / scale: finite labels,
    Newton's third law, and the masks of the unscaled scene (at 1e3 m the forces too)."""
    import dataclasses

    verts, faces, left, right = box_probes
    obj = rigid(verts, faces)
    a = labels_of(obj, verts, left, right)
    params = dataclasses.replace(PARAMS, delta=DELTA * scale, tau=TAU * scale,
                                 k=K / scale)
    hands = {"left": ((left * scale)[None], HAND_FACES, None),
             "right": ((right * scale)[None], HAND_FACES, None)}
    b = reference_labels(hands, (verts * scale)[None], faces, params)
    assert all_finite(b)
    assert newton(b) <= 1e-3 * max(1.0, np.abs(b["left_force"]).sum())
    if scale > 1:
        for key in ("left_contact", "right_contact", "object_contact"):
            np.testing.assert_array_equal(b[key], a[key], err_msg=key)
        assert_close(b["left_force"], a["left_force"], "left_force at 1e3 m")
    else:  # FEATURE_EPS and ON_SURFACE_EPS are absolute: only the depth-sign masks hold
        inside = np.isfinite(a["left_dist"]) & (a["left_dist"] < 0)
        assert np.all(b["left_contact"][inside])


def test_a_hand_entirely_inside_is_exact():
    """Every probe inside the box: exact depths (the distance to the nearest face), every
    vertex in contact, finite forces, Newton's third law."""
    verts, faces = box_mesh()
    rng = np.random.default_rng(6)
    pts = rng.uniform(-0.045, 0.045, (N_PROBES, 3))
    lab = labels_of(rigid(verts, faces), verts, pts, pts + 10.0)
    depth = 0.05 - np.abs(pts).max(axis=1)
    np.testing.assert_allclose(lab["left_dist"][0], -depth, atol=1e-7)
    assert lab["left_contact"].all() and all_finite(lab)
    assert newton(lab) <= 1e-3


def test_non_finite_hands_are_refused_in_one_line():
    from egophi.sim.core.errors import InputError
    from egophi.sim.formats.sequence import validate_arrays

    F, V = 2, 4
    arrays = {"object": np.array("cube"), "object_arti": np.zeros(F),
              "object_rot": np.zeros((F, 3)), "object_trans": np.zeros((F, 3)),
              "left_verts": np.zeros((F, V, 3)), "right_verts": np.zeros((F, V, 3)),
              "left_faces": HAND_FACES[:2] % V, "right_faces": HAND_FACES[:2] % V}
    arrays["left_verts"][1, 2, 0] = np.nan
    with pytest.raises(InputError) as err:
        validate_arrays(arrays, "seq.npz")
    assert "\n" not in str(err.value) and "left_verts" in str(err.value)


# --------------------------------------------------------------------------------------------
# Batch size and chunking (mjx)


@pytest.fixture(scope="module")
def golden_case(tmp_path_factory):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_golden_labels import golden_inputs

    return golden_inputs(tmp_path_factory.mktemp("props"))


@pytest.mark.parametrize("backend", ["cpu", pytest.param("mjx", marks=pytest.mark.slow)])
def test_labels_are_bitwise_the_same_across_batches_and_chunks(golden_case, backend):
    """Batch sizes 4 and 1, and the sequence labelled in two chunks (3 + 1 frames): the same
    bits (`mjx`: three compiles, ~2 min on 2 cores, so slow; device counts: `test_shard`)."""
    from egophi.sim.formats.label_schema import ARRAY_KEYS
    from egophi.sim.label.compute import compute_labels

    seq, scene = golden_case
    run = lambda s, b: compute_labels(s, scene, backend=backend, batch=b,  # noqa: E731
                                      device="cpu", progress=False)
    whole = run(seq, 4)
    ones = run(seq, 1)
    parts = [run(seq.select(np.arange(0, 3)), 4), run(seq.select(np.arange(3, 4)), 4)]
    for key in ARRAY_KEYS:
        a = getattr(whole, key)
        np.testing.assert_array_equal(getattr(ones, key), a, err_msg=f"batch 1: {key}")
        chunked = np.concatenate([getattr(p, key) for p in parts])
        np.testing.assert_array_equal(chunked, a, err_msg=f"chunks: {key}")
