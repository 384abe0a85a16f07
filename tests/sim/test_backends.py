"""Labelling backends against each other: mjx vs the exact reference, mjx vs cpu, hard cases.

Tolerances are named below. Depth error of a vertex: |s_test - s_ref| where both backends put
it in the zone, and the missing depth (delta - s) where only one does, so a vertex dropped by a
broad phase counts as an error too.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh

from egophi.sim.formats.sequence import Sequence
from egophi.sim.label.backends import registry
from egophi.sim.label.compute import compute_labels
from egophi.sim.objects.load import list_builtin_objects, load_object
from egophi.sim.physics.contact import ContactParams
from egophi.sim.physics.surface_query import mesh_pseudonormals

P99_DEPTH_TOL = 0.5e-3  # m, mjx vs reference (the acceptance figure)
MJX_CPU_TOL = 2e-5  # m, float32 MJX refinement vs the float64 cpu backend (the same grids)
CONTACT_AGREEMENT = 0.995  # fraction of hand vertices whose contact mask agrees
OBJECT_F1_MIN = 0.9  # object contact mask (local proximity test) vs reference
PARAMS = ContactParams()
DEFAULT_OBJECTS = ("box_lid",)  # concave lid gap, feature points (one MJX compile: ~20 s CPU)
THIN_OBJECTS = ("laptop", "scissors")  # thin screen, 2.5 mm blades


def _blob(subdivisions=2, size=(0.03, 0.015, 0.01)):
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(ico.vertices) * np.asarray(size), np.asarray(ico.faces, np.int64)


def _random_rotation(rng, scale=1.0):
    from egophi.sim.core.rotation import axis_angle_to_matrix

    return axis_angle_to_matrix(rng.normal(0, scale, 3))


def _probes(rng, posed, faces, n):
    """Points on and around the posed surface: exact vertices / edge midpoints / face centroids
    (s = 0), points offset along the face normal by -10..+19 mm (deep inside to the zone edge),
    and points uniform in the padded bounding box (concave regions, the lid gap)."""
    pseudo = mesh_pseudonormals(posed, faces)
    k = n // 6
    t = rng.integers(len(faces), size=n)
    tri = posed[faces[t]]
    vert = posed[rng.integers(len(posed), size=k)]
    edge = 0.5 * (tri[:k, 0] + tri[:k, 1])
    cent = tri[k:2 * k].mean(1)
    w = rng.dirichlet(np.ones(3), size=n)
    surf = np.einsum("ni,nij->nj", w, tri)
    off = surf + pseudo.face[t] * rng.uniform(-0.010, 0.019, (n, 1))
    lo, hi = posed.min(0) - PARAMS.delta, posed.max(0) + PARAMS.delta
    vol = rng.uniform(lo, hi, (n, 3))
    pts = np.concatenate([vert, edge, cent, off[:2 * k], vol[:n - 5 * k]])
    return pts[:n]


# Feature points in the box_lid template frame (base: 12 x 9 x 5.8 cm, bottom face at z = 0,
# flat around its centre): 1 cm inside, exactly on the face, 5 mm outside, beyond the zone.
BOX_FEATURES = np.array([[0.0, 0.0, 0.010], [0.0, 0.0, 0.0], [0.0, 0.0, -0.005],
                         [0.0, 0.0, -0.030], [0.02, -0.01, 0.002]])
BOX_FEATURE_DIST = np.array([-0.010, 0.0, 0.005, np.inf, -0.002])
FEATURE_FRAME = 3
BLOB_FRAMES = (1, 4, 5)  # frames whose hands are both blobs (or absent): object contact F1


@functools.cache
def contact_rich_sequence(name: str, seed: int = 0, num_frames: int = 8) -> Sequence:
    """Deterministic contact-rich frames of one object.

    The right hand is always an ellipsoid blob pressed up to 1 cm into the surface. The left
    "hand" is a cloud of probe points (`_probes`, on an icosphere's topology) in frames 0, 2,
    3, 6; in frame 3 it also holds `BOX_FEATURES` (box_lid only); it is a blob in frames 4, 5,
    absent (valid = False, NaN vertices) in frame 1, and both hands are far away in the last.
    Frame 0 has the lid slightly open (a concave gap).
    """
    obj = load_object(name)
    rng = np.random.default_rng(seed)
    bv, bf = _blob()
    V = len(bv)
    lo, hi = obj.arti_range
    arti = rng.uniform(lo, lo + 0.6 * (hi - lo), num_frames)
    arti[0] = lo + 0.15 * (hi - lo)
    rot = rng.normal(0, 0.5, (num_frames, 3))
    trans = rng.normal(0, 0.2, (num_frames, 3))
    posed = obj.pose(arti, rot, trans)
    pseudo_v = [mesh_pseudonormals(p, obj.faces).vert for p in posed]

    def blob(f):
        i = rng.integers(obj.num_verts)
        centre = posed[f, i] - pseudo_v[f][i] * rng.uniform(0.0, 0.01)
        return bv @ _random_rotation(rng).T + centre

    left = np.zeros((num_frames, V, 3))
    right = np.zeros((num_frames, V, 3))
    for f in range(num_frames):
        right[f] = blob(f)
        left[f] = blob(f) if f in BLOB_FRAMES else _probes(rng, posed[f], obj.faces, V)
    if name == "box_lid":
        from egophi.sim.core.rotation import axis_angle_to_matrix

        R = axis_angle_to_matrix(rot[FEATURE_FRAME])
        left[FEATURE_FRAME, :len(BOX_FEATURES)] = BOX_FEATURES @ R.T + trans[FEATURE_FRAME]
    left[-1] += 5.0
    right[-1] += 5.0
    left_valid = np.ones(num_frames, bool)
    left_valid[1] = False
    left[1] = np.nan  # garbage in an invalid frame must not matter
    return Sequence(object=name, object_arti=arti, object_rot=rot, object_trans=trans,
                    left_verts=left, right_verts=right, left_faces=bf, right_faces=bf,
                    left_valid=left_valid, right_valid=np.ones(num_frames, bool), name=name)


_SCENES: dict = {}


def scene_for(name: str, seq: Sequence, root):
    from egophi.sim.scene.build import build_scene

    key = (name, id(seq))
    if key not in _SCENES:
        _SCENES[key] = build_scene(name, root / f"scene_{name}", sequence=seq, progress=False)
    return _SCENES[key]


_LABELS: dict = {}


def labels_for(name: str, backend: str, root):
    key = (name, backend)
    if key not in _LABELS:
        seq = contact_rich_sequence(name)
        scene = scene_for(name, seq, root) if registry.get(backend).needs_scene else None
        _LABELS[key] = compute_labels(seq, scene, backend=backend, batch=8, device="cpu",
                                      progress=False)
    return _LABELS[key]


def depth_errors(ref_dist, test_dist, delta=PARAMS.delta):
    """Per-vertex depth error over the union of both zones (module docstring)."""
    r, t = np.asarray(ref_dist, np.float64), np.asarray(test_dist, np.float64)
    fr, ft = np.isfinite(r), np.isfinite(t)
    err = np.zeros(r.shape)
    both = fr & ft
    err[both] = np.abs(r[both] - t[both])
    err[fr & ~ft] = delta - r[fr & ~ft]
    err[ft & ~fr] = delta - t[ft & ~fr]
    return err[fr | ft]


def f1(pred, ref):
    tp = np.sum(pred & ref)
    return 2 * tp / max(1, pred.sum() + ref.sum())


def _check_against_reference(name, root):
    ref = labels_for(name, "reference", root)
    mjx = labels_for(name, "mjx", root)
    errs = []
    for side in ("left", "right"):
        force, contact, dist = mjx.hand(side)
        rforce, rcontact, rdist = ref.hand(side)
        assert not np.isnan(force).any() and not np.isnan(dist).any()
        e = depth_errors(rdist, dist)
        errs.append(e)
        assert np.mean(contact == rcontact) >= CONTACT_AGREEMENT, side
        # forces: same depth and normal -> same force, up to k * depth error. On the surface
        # (|s| < 10 um) the normal is any of the feature's normal cone (float32 noise decides):
        # there only the magnitude k delta and a direction within 90 degrees are required.
        both = np.isfinite(rdist) & np.isfinite(dist) & rcontact & contact
        on = both & (np.abs(rdist) < 1e-5)
        off = both & ~on
        df = np.linalg.norm(force[off] - rforce[off], axis=-1)
        assert np.percentile(df, 99) <= PARAMS.spring_constant * P99_DEPTH_TOL + 1e-3, side
        mag = np.linalg.norm(force[on], axis=-1)
        np.testing.assert_allclose(mag, PARAMS.spring_constant * PARAMS.delta, rtol=1e-3)
        assert np.all(np.sum(force[on] * rforce[on], -1) > 0)
    e = np.concatenate(errs)
    assert len(e) > 300, "the case must be contact rich"
    assert np.percentile(e, 99) <= P99_DEPTH_TOL, f"p99 depth error {np.percentile(e, 99)} m"
    # invalid left frame and the far frame: nothing
    assert not mjx.left_contact[1].any() and np.isinf(mjx.left_dist[1]).all()
    assert not mjx.object_contact[-1].any() and not mjx.object_force[-1].any()
    # Newton's third law per frame
    total = mjx.object_force.sum(1) + mjx.left_force.sum(1) + mjx.right_force.sum(1)
    scale = np.abs(mjx.right_force).sum((1, 2))[:, None] + 1.0
    assert np.all(np.abs(total) <= 1e-5 * scale)
    # object contact: the local proximity test against the reference's full test, in frames
    # whose hands are real closed meshes (the probe clouds' "surface" is meaningless)
    frames = list(BLOB_FRAMES)
    assert f1(mjx.object_contact[frames], ref.object_contact[frames]) >= OBJECT_F1_MIN
    assert mjx.meta["backend"] == "mjx" and ref.meta["backend"] == "reference"
    return np.percentile(e, 50), np.percentile(e, 99)


@pytest.mark.parametrize("name", DEFAULT_OBJECTS)
def test_mjx_matches_reference(name, tmp_path_factory):
    _check_against_reference(name, tmp_path_factory.getbasetemp())


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in list_builtin_objects() if n not in DEFAULT_OBJECTS])
def test_mjx_matches_reference_all_objects(name, tmp_path_factory):
    _check_against_reference(name, tmp_path_factory.getbasetemp())


def _check_refinement_against_reference(name, root):
    """The exact part grids in float64 on the host (`cpu`, no scene) vs the reference."""
    ref = labels_for(name, "reference", root)
    cpu = labels_for(name, "cpu", root)
    e = np.concatenate([depth_errors(ref.hand(s)[2], cpu.hand(s)[2]) for s in ("left", "right")])
    assert len(e) > 300
    assert np.percentile(e, 99) <= P99_DEPTH_TOL
    for s in ("left", "right"):
        assert np.mean(cpu.hand(s)[1] == ref.hand(s)[1]) >= CONTACT_AGREEMENT
    frames = list(BLOB_FRAMES)
    assert f1(cpu.object_contact[frames], ref.object_contact[frames]) >= OBJECT_F1_MIN


@pytest.mark.parametrize("name", THIN_OBJECTS[:1])
def test_thin_parts_refinement_matches_reference(name, tmp_path_factory):
    _check_refinement_against_reference(name, tmp_path_factory.getbasetemp())


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in list_builtin_objects() if n not in THIN_OBJECTS[:1]])
def test_refinement_matches_reference_all_objects(name, tmp_path_factory):
    _check_refinement_against_reference(name, tmp_path_factory.getbasetemp())


@pytest.mark.parametrize("name", DEFAULT_OBJECTS[:1])
def test_mjx_matches_cpu_on_the_same_grids(name, tmp_path_factory):
    root = tmp_path_factory.getbasetemp()
    mjx = labels_for(name, "mjx", root)
    cpu = labels_for(name, "cpu", root)
    for side in ("left", "right"):
        a, b = mjx.hand(side)[2], cpu.hand(side)[2]
        fa, fb = np.isfinite(a), np.isfinite(b)
        # the grid zones (float32 on the device, float64 on the host) hold the same vertices ...
        assert np.mean(fa == fb) >= 0.999, side
        # ... and the float32 / float64 refinements agree
        both = fa & fb
        assert np.abs(a[both] - b[both]).max() <= MJX_CPU_TOL
        np.testing.assert_array_equal(mjx.hand(side)[1] & both, cpu.hand(side)[1] & both)
    # the object masks: each against the reference (`test_mjx_matches_reference`,
    # `test_cpu_object_mask_is_the_reference_inside_the_hand`)


def test_cpu_object_mask_is_the_reference_inside_the_hand(tmp_path_factory):
    """The exact object mask of every backend equals the reference's on every contact-rich
    box_lid frame (blob hands up to 1 cm deep in the object: object vertices deep inside a hand;
    probe-cloud "hands" on an icosphere's faces, which fold through themselves: about 1100
    object vertices there have a closest sheet saying inside where the winding number is 0,
    outside by the rule, `physics.contact.object_contact_reference`)."""
    root = tmp_path_factory.getbasetemp()
    ref = labels_for("box_lid", "reference", root)
    for backend in registry.names():
        np.testing.assert_array_equal(labels_for("box_lid", backend, root).object_contact,
                                      ref.object_contact, err_msg=backend)


# --------------------------------------------------------------------------- hard cases

def test_feature_points_deep_on_face_outside(tmp_path_factory):
    """1 cm inside, exactly on the face, 5 mm outside, beyond the zone: every backend."""
    from egophi.sim.core.rotation import axis_angle_to_matrix

    root = tmp_path_factory.getbasetemp()
    seq = contact_rich_sequence("box_lid")
    R = axis_angle_to_matrix(seq.object_rot[FEATURE_FRAME])
    k, delta = PARAMS.spring_constant, PARAMS.delta
    n_out = -R[:, 2]  # outward normal of the bottom face, world frame
    n = len(BOX_FEATURES)
    for backend in registry.names():
        lab = labels_for("box_lid", backend, root)
        d = lab.left_dist[FEATURE_FRAME, :n]
        np.testing.assert_allclose(d, BOX_FEATURE_DIST, atol=2e-6, err_msg=backend)
        c = lab.left_contact[FEATURE_FRAME, :n]
        np.testing.assert_array_equal(c, [True, True, False, False, True])
        f = lab.left_force[FEATURE_FRAME, :n]
        expect = k * np.maximum(0, delta - np.nan_to_num(BOX_FEATURE_DIST, posinf=1))[:, None] * n_out
        expect[~c] = 0
        np.testing.assert_allclose(f, expect, atol=k * 2e-6, err_msg=backend)


def test_invalid_and_far_frames_have_no_labels(tmp_path_factory):
    root = tmp_path_factory.getbasetemp()
    for backend in registry.names():
        lab = labels_for("box_lid", backend, root)
        assert not lab.left_force[1].any() and not lab.left_contact[1].any()
        assert np.isinf(lab.left_dist[1]).all()
        assert lab.right_contact[1].any()  # the other hand still labelled
        for key in ("left_force", "right_force", "object_force", "object_contact",
                    "left_contact", "right_contact"):
            assert not getattr(lab, key)[-1].any(), (backend, key)
        for key in ("left_force", "right_force", "left_dist", "right_dist", "object_force"):
            assert not np.isnan(getattr(lab, key)).any()


def test_compute_labels_rejects_mismatched_inputs(tmp_path_factory):
    from egophi.sim.core.errors import InputError

    root = tmp_path_factory.getbasetemp()
    seq = contact_rich_sequence("box_lid")
    scene = scene_for("box_lid", seq, root)
    with pytest.raises(InputError, match="backend"):
        compute_labels(seq, scene, backend="nope")
    with pytest.raises(InputError, match="scene"):
        compute_labels(seq, None, backend="mjx")
    with pytest.raises(InputError, match="does not match the scene"):
        compute_labels(seq.replace(object="cube"), scene, backend="cpu")
    with pytest.raises(InputError, match="vertices per frame"):
        compute_labels(seq.replace(left_verts=seq.left_verts[:, :10]), scene, backend="cpu")


# --------------------------------------------------------------------------- gradients

GRAD_RTOL = 1e-3


def test_grad_of_total_force_matches_finite_differences(tmp_path_factory):
    """d(sum w . force)/d(object translation) and /dk through the exact refinement, against
    central differences of the float64 cpu backend (the function is linear here, so the
    differences are exact up to rounding). Smooth case: a small blob 0.5..3.5 mm inside the
    cube's flat top face, away from mesh edges (at an exact tie between a triangle's edge region
    and its neighbour's interior, the gradient of the normal is one-sided)."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.core.rotation import axis_angle_to_matrix
    from egophi.sim.label.backends.mjx import label_frames_jax
    from egophi.sim.label.backends.mjx_arrays import make_scene_arrays
    from egophi.sim.scene.build import build_scene

    obj = load_object("cube")
    lo, hi = obj.verts.min(0), obj.verts.max(0)
    c = 0.5 * (lo + hi)
    bv, bf = _blob(subdivisions=0, size=(0.0015, 0.0015, 0.0015))
    hv = bv + [c[0] + 0.0123, c[1] - 0.0047, hi[2] - 0.002]
    rot, trans = np.array([[0.1, -0.2, 0.3]]), np.array([[0.05, 0.0, 0.1]])
    lw = hv @ axis_angle_to_matrix(rot[0]).T + trans[0]
    seq = Sequence(object="cube", object_arti=np.zeros(1), object_rot=rot, object_trans=trans,
                   left_verts=lw[None], right_verts=lw[None] + 5.0, left_faces=bf, right_faces=bf)
    scene = build_scene("cube", tmp_path_factory.mktemp("grad") / "scene", sequence=seq,
                        progress=False)
    V = len(hv)
    sa = make_scene_arrays(scene, bf, bf, V, V)
    w = np.array([0.3, -0.5, 1.0])

    def total(tr, params):
        o = label_frames_jax(sa, jnp.asarray(lw[None], jnp.float32),
                             jnp.asarray(lw[None] + 5.0, jnp.float32), jnp.zeros(1),
                             jnp.asarray(rot, jnp.float32), tr, params)
        return jnp.sum(o["left_force"] * jnp.asarray(w, jnp.float32))

    # the ContactParams pytree itself is differentiated: its gradient is a ContactParams
    g_t, g_p = jax.jit(jax.grad(total, argnums=(0, 1)))(
        jnp.asarray(trans, jnp.float32), ContactParams(k=5000.0, delta=0.02).resolved())
    g_k, g_d = g_p.k, g_p.delta

    def total64(tr=trans, k=5000.0, delta=0.02):
        lab = compute_labels(seq.replace(object_trans=tr), scene, backend="cpu",
                             progress=False, params=ContactParams(k=k, delta=delta))
        assert lab.left_contact.all()
        return float(np.sum(lab.left_force.astype(np.float64) * w))

    h = 1e-4
    fd_t = np.array([(total64(tr=trans + h * e) - total64(tr=trans - h * e)) / (2 * h)
                     for e in np.eye(3)[:, None, :]])
    fd_k = (total64(k=5010.0) - total64(k=4990.0)) / 20.0
    # linear in delta too; stay below the scene's sphere radius (0.02 m)
    fd_d = (total64(delta=0.0199) - total64(delta=0.0197)) / 2e-4
    np.testing.assert_allclose(np.asarray(g_t)[0], fd_t, rtol=GRAD_RTOL,
                               atol=GRAD_RTOL * np.abs(fd_t).max())
    np.testing.assert_allclose(float(g_k), fd_k, rtol=GRAD_RTOL)
    np.testing.assert_allclose(float(g_d), fd_d, rtol=GRAD_RTOL)
    assert np.all(np.isfinite(np.asarray(g_t)))


# --------------------------------------------------------------------------- degenerate input

def _degenerate_cube(root):
    """The built-in cube with zero-area slivers on its top face: each split edge (a, b) gets a
    midpoint m, its triangle (a, b, c) becomes (a, m, c) + (m, b, c), and the collinear sliver
    (a, b, m) closes the surface again (still closed and consistently oriented)."""
    import json
    import shutil

    from egophi.sim.objects.load import builtin_objects_dir

    obj = load_object("cube")
    verts, faces = list(map(tuple, obj.verts)), [tuple(f) for f in obj.faces]
    top = obj.verts[:, 2].max()
    cen = obj.verts[obj.faces].mean(1)
    inner = np.isclose(cen[:, 2], top) & np.all(np.abs(cen[:, :2]) < 0.03, axis=1)
    chosen = np.flatnonzero(inner)[::5][:10]  # flat top, away from the rounded edges
    mids = []
    for t in chosen:
        a, b, c = faces[t]
        verts.append(tuple(0.5 * (obj.verts[a] + obj.verts[b])))
        m = len(verts) - 1
        mids.append(verts[m])
        faces[t] = (a, m, c)
        faces += [(m, b, c), (a, b, m)]
    d = root / "degcube"
    d.mkdir(exist_ok=True)
    src = builtin_objects_dir() / "cube"
    shutil.copy(src / "object.json", d / "object.json")
    (d / "parts.json").write_text(json.dumps([0] * len(verts)))
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}"
                                                             for a, b, c in faces]
    (d / "mesh.obj").write_text("\n".join(lines) + "\n")
    return d, np.array(mids)


@pytest.fixture(scope="module")
def degenerate_case(tmp_path_factory):
    from egophi.sim.scene.build import build_scene

    root = tmp_path_factory.mktemp("degenerate")
    d, mids = _degenerate_cube(root)
    obj = load_object(d)
    assert len(obj.faces) == 1200 + 2 * len(mids)
    rng = np.random.default_rng(7)
    n = len(mids)
    # on the slivers (their midpoints), 2 mm inside / outside them, and jittered around them
    pts = np.concatenate([mids, mids - [0, 0, 0.002], mids + [0, 0, 0.002],
                          mids + rng.normal(0, 0.003, (n, 3))])
    bv, bf = _blob(subdivisions=1)
    V = len(bv)
    left = np.zeros((1, V, 3))
    left[0, :len(pts)] = pts
    left[0, len(pts):] = pts[0] + [0, 0, 0.5]
    seq = Sequence(object=str(d), object_arti=np.zeros(1), object_rot=np.zeros((1, 3)),
                   object_trans=np.zeros((1, 3)), left_verts=left, right_verts=left + 3.0,
                   left_faces=bf, right_faces=bf)
    # one hull for the (convex) cube: CoACD 1.0.14 aborts the process on collinear slivers
    from egophi.sim.scene.decompose import DecompositionSettings

    scene = build_scene(obj, root / "scene", sequence=seq, progress=False,
                        decomposition=DecompositionSettings(single_hull_below=10.0))
    return seq, scene, len(pts), n


def _check_degenerate(lab, ref, num_points, n):
    d, rd = lab.left_dist[0, :num_points], ref.left_dist[0, :num_points]
    assert np.isfinite(d).all() and not np.isnan(lab.left_force).any()
    np.testing.assert_allclose(d, rd, atol=2e-6)
    np.testing.assert_allclose(d[:3 * n], np.repeat([0.0, -0.002, 0.002], n), atol=2e-6)
    # the slivers carry no normal: forces point along the top face's +z
    f = lab.left_force[0, :2 * n]
    np.testing.assert_allclose(f / np.linalg.norm(f, axis=-1, keepdims=True),
                               np.tile([0.0, 0.0, 1.0], (2 * n, 1)), atol=1e-4)


def test_degenerate_triangles_in_the_mesh(degenerate_case):
    seq, scene, num_points, n = degenerate_case
    ref = compute_labels(seq, None, backend="reference", progress=False)
    cpu = compute_labels(seq, scene, backend="cpu", progress=False)
    _check_degenerate(cpu, ref, num_points, n)


@pytest.mark.slow
def test_degenerate_triangles_in_the_mesh_mjx(degenerate_case):
    seq, scene, num_points, n = degenerate_case
    ref = compute_labels(seq, None, backend="reference", progress=False)
    lab = compute_labels(seq, scene, backend="mjx", batch=1, device="cpu", progress=False)
    _check_degenerate(lab, ref, num_points, n)


# --- candidate grid of the MJX refinement (knn_grid) ------------------------------------------

GRID_RADIUS = 0.041  # m, what make_scene_arrays uses: twice a 20.5 mm sphere radius


def _grid_and_brute(name, rng, n=3000):
    """Grid K-nearest vs brute force on points within GRID_RADIUS of the articulated surface.

    Returns (grid distances (n,K), brute distances (n,K), in-overflow-cell mask (n,)).
    """
    import jax.numpy as jnp

    from egophi.sim.core.rotation import axis_angle_to_matrix
    from egophi.sim.geometry.knn_grid import PartGrid, build_object_grids, grid_nearest_jax

    obj = load_object(name)
    K = 8
    g_np, flags, stats = build_object_grids(obj, K, GRID_RADIUS)
    verts = np.asarray(obj.verts, np.float64)
    moving = np.asarray(obj.parts) == 1
    arti = float(rng.uniform(-0.8, 0.8)) if moving.any() else 0.0
    Ra = axis_angle_to_matrix(np.asarray(obj.axis, np.float64) * arti)
    pivot = np.asarray(obj.pivot, np.float64)
    posed = np.where(moving[:, None], (verts - pivot) @ Ra.T + pivot, verts)
    faces = np.asarray(obj.faces, np.int64)
    pseudo = mesh_pseudonormals(posed, faces)
    t = rng.integers(len(faces), size=n)
    surf = np.einsum("ni,nij->nj", rng.dirichlet(np.ones(3), size=n), posed[faces[t]])
    pts = surf + pseudo.face[t] * rng.uniform(-GRID_RADIUS, GRID_RADIUS, (n, 1))
    pts[: n // 10] = posed[rng.integers(len(posed), size=n // 10)]  # exact vertices (ties)
    grids = [PartGrid(lo=jnp.asarray(g["lo"]), inv_cell=jnp.asarray(g["inv_cell"]),
                      shape=jnp.asarray(g["shape"]), cells=jnp.asarray(g["cells"])) for g in g_np]
    Ra_j = jnp.asarray(Ra, jnp.float32)
    piv = jnp.asarray(pivot, jnp.float32)
    frames = [(lambda p: (p - piv) @ Ra_j + piv) if m else (lambda p: p) for m in flags]
    ids = np.asarray(grid_nearest_jax(jnp.asarray(pts, jnp.float32),
                                      jnp.asarray(posed, jnp.float32), grids, frames, K))
    d_grid = np.sort(np.linalg.norm(posed[ids] - pts[:, None], axis=-1), 1)
    d_all = np.linalg.norm(posed[None] - pts[:, None], axis=-1)
    d_brute = np.sort(np.partition(d_all, K - 1, axis=1)[:, :K], 1)
    # points of overflowing cells (reported by the builder; the grid may be approximate there)
    in_over = np.zeros(n, bool)
    for g, m, st in zip(g_np, flags, stats):
        if not st.overflow_cells:
            continue
        q = (pts - pivot) @ Ra + pivot if m else pts
        c = np.floor((q - g["lo"]) * g["inv_cell"]).astype(int)
        inside = np.all((c >= 0) & (c < g["shape"]), 1)
        c = np.clip(c, 0, g["shape"] - 1)
        flat = (c[:, 0] * g["shape"][1] + c[:, 1]) * g["shape"][2] + c[:, 2]
        full = g["cells"][flat, -1] >= 0  # a full list: possibly truncated
        in_over |= inside & full
    return d_grid, d_brute, in_over, stats


GRID_FAST = ("box_lid", "notebook")  # the other built-ins (seconds of grid build each): slow


@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n in GRID_FAST else pytest.mark.slow)
                                  for n in list_builtin_objects()])
def test_grid_nearest_vertices_match_brute_force(name):
    """Exact wherever the builder reports no truncation; near-ties only in truncated cells."""
    rng = np.random.default_rng(7)
    d_grid, d_brute, in_over, stats = _grid_and_brute(name, rng)
    ok = ~in_over
    assert ok.mean() > 0.9
    # float32 posing: distances agree to ~1e-7 m where the grid is exact
    np.testing.assert_allclose(d_grid[ok], d_brute[ok], atol=2e-6)
    # never closer than the truth (grid answers are real vertices)
    assert np.all(d_grid >= d_brute - 2e-6)
    for st in stats:
        assert st.list_len <= 128


def test_grid_overflow_is_reported_and_bounded():
    """box_lid (the benchmark object) builds without truncated cells; lists stay short."""
    from egophi.sim.geometry.knn_grid import build_object_grids

    _, _, stats = build_object_grids(load_object("box_lid"), 8, GRID_RADIUS)
    assert all(st.overflow_cells == 0 for st in stats)
    assert all(st.mean_len < 64 for st in stats)


def test_pipelined_batches_and_remembered_zone(tmp_path_factory):
    """Batches of 3 (one in flight while the last is fetched, last one padded) give the labels
    of one 8-frame call; a second call on the same scene starts at the grown max_zone."""
    from egophi.sim.label.backends import mjx as bm

    root = tmp_path_factory.getbasetemp()
    one = labels_for("box_lid", "mjx", root)
    seq = contact_rich_sequence("box_lid")
    scene = scene_for("box_lid", seq, root)
    kw = dict(batch=3, device="cpu", progress=False)
    out, meta = bm.label_sequence(seq, scene, PARAMS, **kw)
    for s in ("left", "right"):
        np.testing.assert_array_equal(out[f"{s}_contact"], one.hand(s)[1])
        np.testing.assert_allclose(out[f"{s}_dist"], one.hand(s)[2], atol=1e-7)
    np.testing.assert_allclose(out["object_force"], one.object_force, atol=1e-4)
    out2, meta2 = bm.label_sequence(seq, scene, PARAMS, **kw)
    assert meta2["zone_reruns"] == 0
    assert meta2["max_zone"] == meta["max_zone"] >= meta["max_zone_vertices"]
    np.testing.assert_array_equal(out2["object_contact"], out["object_contact"])


def test_remembered_zone_rule():
    from egophi.sim.label import zones
    from egophi.sim.label.backends import mjx as bm

    class FakeArrays:  # only what the rule reads
        def __init__(self, n, v):
            self.num_slots = n
            self.object_verts = np.zeros((v, 3))

    small = FakeArrays(zones.SMALL_ZONE, bm.SMALL_OBJECT)
    big = FakeArrays(1556, 5000)
    assert bm.remembered_zone(small) == (zones.SMALL_ZONE, bm.SMALL_OBJECT)
    assert bm.remembered_zone(big) == (512, 2048)
    bm.remember_zone(big, (1024, 4096))
    assert bm.remembered_zone(big) == (1024, 4096)
    assert bm.remembered_zone(FakeArrays(1556, 5000)) == (512, 2048)  # per scene arrays object
    # the mask packs a batch's tests: max_obj grows to 1.25 x their mean per frame (buckets)
    res = {"num_zone": np.array([3, 700, 5]), "num_obj": np.array([1, 9, 9000])}
    assert bm.grown_zone(big, (512, 2048), res, 3) == (768, 4096)
    assert bm.grown_zone(big, (512, 2048), res, 1) == (512, 2048)
