"""The built-in procedural hand: a valid closed mesh, real size, MANO frame, sensible rig."""

import time

import numpy as np
import pytest
import trimesh

from egophi.sim.hands import builtin as bh
from egophi.sim.hands.builtin import builtin_hand, finger_curl_pose
from egophi.sim.hands.load import load_hand
from egophi.sim.hands.surface import build_surface

_MIRROR = np.array([-1.0, 1.0, 1.0])
_AA_MIRROR = np.tile([1.0, -1.0, -1.0], 15)
THUMB, INDEX, MIDDLE, RING, PINKY = range(5)  # tip order


def _mesh(verts, faces):
    return trimesh.Trimesh(verts, faces, process=False)


def _pose(model, hand_pose, betas=None, go=None):
    hand_pose = np.atleast_2d(hand_pose)
    return model.forward(go if go is not None else np.zeros((len(hand_pose), 3)), hand_pose, betas)


@pytest.mark.parametrize("side", ["right", "left"])
def test_rest_mesh_is_closed_oriented_manifold(side):
    model = builtin_hand(side)
    mesh = _mesh(model.v_template, model.faces)
    assert model.num_verts <= 1000
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.euler_number == 2  # one closed genus-0 surface
    assert mesh.volume > 2e-4  # m³: ~270 cm³, a real hand's order of magnitude
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.area_faces.min() > 1e-8
    # Outward: rays from outside hit front faces first (normals face the viewer along -x).
    origin = np.array([[0.3, 0.0, 0.004]])
    hit, _, _ = mesh.ray.intersects_location(origin, np.array([[-1.0, 0, 0]]), multiple_hits=False)
    first = mesh.ray.intersects_first(origin, np.array([[-1.0, 0, 0]]))
    assert len(hit) == 1 and mesh.face_normals[first[0]][0] > 0


def test_size_and_mano_frame():
    model = builtin_hand("right")
    j = model.rest_joints()
    tips = model.v_template[model.tip_vertex_ids]
    length = np.linalg.norm(tips[MIDDLE] - j[0])
    assert 0.18 <= length <= 0.19, length
    extent = np.ptp(model.v_template, axis=0)
    assert 0.18 < extent[0] < 0.21 and 0.03 < extent[1] < 0.06
    # Wrist at +x, fingers toward -x, thumb toward +z, index..pinky from +z to -z.
    assert np.all(tips[[INDEX, MIDDLE, RING, PINKY], 0] < j[0, 0] - 0.12)
    z = tips[:, 2]
    assert z[THUMB] > z[INDEX] > z[MIDDLE] > z[RING] > z[PINKY]
    # Palm faces -y: the thumb and the palmar skin lie below the dorsal skin.
    assert j[15, 1] < 0 and j[0, 1] == pytest.approx(0.0, abs=1e-9)
    # Flexion (+rotation about the flexion axes) of a right finger about +z moves its tip to -y.
    np.testing.assert_allclose(bh._right_rig()["axes"][3], [0, 0, 1], atol=0.02)


def test_rig_arrays():
    model = builtin_hand("right")
    w = model.weights
    assert w.shape == (model.num_verts, 16) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(1), 1.0)
    assert np.all(model.J_regressor >= 0)
    np.testing.assert_allclose(model.J_regressor.sum(1), 1.0)
    rig = bh._right_rig()
    np.testing.assert_allclose(model.rest_joints(), rig["joints"], atol=1e-6)
    assert model.posedirs.shape == (model.num_verts, 3, 0)
    assert model.shapedirs.shape == (model.num_verts, 3, 10)
    assert np.all(model.shapedirs[:, :, 5:] == 0) and np.all(np.abs(model.shapedirs[:, :, :5]).max(
        axis=(0, 1)) > 1e-4)
    # Each fingertip vertex is skinned to its finger's last joint only.
    np.testing.assert_allclose(w[model.tip_vertex_ids][:, [15, 3, 6, 12, 9]], np.eye(5), atol=1e-9)
    comps = model.hands_components
    np.testing.assert_allclose(comps @ comps.T, np.eye(45), atol=1e-10)


def test_left_is_mirror_of_right():
    right, left = builtin_hand("right"), builtin_hand("left")
    np.testing.assert_array_equal(left.v_template, right.v_template * _MIRROR)
    np.testing.assert_array_equal(left.faces, right.faces[:, ::-1])
    assert left.side == "left" and _mesh(left.v_template, left.faces).volume > 0
    rng = np.random.default_rng(0)
    go, hp, betas = rng.normal(size=(3, 3)), rng.normal(scale=0.5, size=(3, 45)), rng.normal(
        size=(3, 10))
    r = right.forward(go, hp, betas)
    ll = left.forward(go * _AA_MIRROR[:3], hp * _AA_MIRROR, betas)
    np.testing.assert_allclose(ll.vertices, r.vertices * _MIRROR, atol=1e-12)
    np.testing.assert_allclose(ll.joints, r.joints * _MIRROR, atol=1e-12)
    np.testing.assert_allclose(finger_curl_pose(0.3, "left"), finger_curl_pose(0.3) * _AA_MIRROR)


@pytest.mark.parametrize("side", ["right", "left"])
def test_index_curl_brings_tip_to_palm_and_leaves_others(side):
    model = builtin_hand(side, flat_hand_mean=True)
    rest = _pose(model, np.zeros(45))
    curl = np.zeros(5)
    curl[INDEX] = np.pi / 6  # 30° at each of the three joints: 90° in all
    bent = _pose(model, finger_curl_pose(curl, side))
    j = rest.joints[0]
    tip0, tip1 = rest.vertices[0, model.tip_vertex_ids[INDEX]], bent.vertices[0,
                                                                             model.tip_vertex_ids[INDEX]]
    # The tip goes palmward (-y) by several centimetres and back toward the wrist.
    assert tip1[1] < tip0[1] - 0.04
    assert abs(tip1[0] - j[0, 0]) < abs(tip0[0] - j[0, 0]) - 0.03
    palm_centre = rest.vertices[0][model.weights[:, 0] > 0.99].mean(axis=0)
    assert np.linalg.norm(tip1 - palm_centre) < np.linalg.norm(tip0 - palm_centre) - 0.02
    # The finger bends as a chain: the final segment points palmward, no vertex flies off.
    dip, tipjoint = bent.joints[0, 3], bent.joints[0, 17]
    assert (tipjoint - dip)[1] < -0.01
    moved = np.linalg.norm(bent.vertices[0] - rest.vertices[0], axis=1)
    assert moved.max() < 0.1
    others = model.weights[:, [4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]].sum(1) > 0.999
    assert moved[others].max() < 1e-12
    np.testing.assert_allclose(bent.joints[0, [16, 18, 19, 20]], rest.joints[0, [16, 18, 19, 20]],
                               atol=1e-12)


def test_random_poses_and_shapes_stay_finite():
    model = builtin_hand("right")
    rng = np.random.default_rng(1)
    out = model.forward(rng.normal(size=(16, 3)), rng.normal(scale=1.0, size=(16, 45)),
                        rng.normal(scale=2.0, size=(16, 10)), rng.normal(size=(16, 3)))
    assert np.all(np.isfinite(out.vertices)) and np.all(np.isfinite(out.joints))
    # A grasp keeps the mesh closed and gives a plausible (positive) volume.
    grasp = _pose(model, finger_curl_pose([0.5, 1.0, 1.1, 1.15, 1.2]))
    mesh = _mesh(grasp.vertices[0], model.faces)
    assert mesh.is_watertight and 1e-4 < mesh.volume < 5e-4


def test_shape_directions_do_what_they_say():
    model = builtin_hand("right")
    go, hp = np.zeros((1, 3)), np.zeros((1, 45))
    base = model.forward(go, hp)

    def hand_length(out):
        return np.linalg.norm(out.joints[0, 18] - out.joints[0, 0])

    def palm_width(out):
        return out.joints[0, 1, 2] - out.joints[0, 7, 2]

    def finger(out):
        return np.linalg.norm(out.joints[0, 18] - out.joints[0, 4])

    def thumb(out):
        return np.linalg.norm(out.joints[0, 16] - out.joints[0, 13])

    def radius(out):
        a, b = out.joints[0, 5], out.joints[0, 6]
        axis = (b - a) / np.linalg.norm(b - a)
        rel = out.vertices[0][model.weights[:, 5] > 0.6] - a
        return np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1).mean()

    def with_beta(i, value=1.0):
        b = np.zeros((1, 10))
        b[0, i] = value
        return model.forward(go, hp, b)

    assert hand_length(with_beta(0)) / hand_length(base) == pytest.approx(1.04, abs=0.005)
    assert palm_width(with_beta(1)) / palm_width(base) == pytest.approx(1.05, abs=0.01)
    assert finger(with_beta(2)) / finger(base) == pytest.approx(1.05, abs=0.01)
    assert radius(with_beta(3)) / radius(base) > 1.04
    assert thumb(with_beta(4)) / thumb(base) > 1.04
    assert abs(finger(with_beta(4)) - finger(base)) < 1e-9  # thumb length leaves fingers alone


def test_pca_synergy_curls_all_fingers():
    model = builtin_hand("right", use_pca=True, num_pca_comps=6, flat_hand_mean=True)
    rest = model.forward(np.zeros((1, 3)), np.zeros((1, 6)))
    coeffs = np.zeros((1, 6))
    coeffs[0, 0] = 2.5
    curled = model.forward(np.zeros((1, 3)), coeffs)
    dy = curled.joints[0, 16:, 1] - rest.joints[0, 16:, 1]
    assert np.all(dy < -0.01), dy


def test_relaxed_mean_is_default_like_mano():
    relaxed = builtin_hand("right").forward(np.zeros((1, 3)), np.zeros((1, 45)))
    flat = builtin_hand("right", flat_hand_mean=True).forward(np.zeros((1, 3)), np.zeros((1, 45)))
    assert np.all(relaxed.joints[0, 17:, 1] < flat.joints[0, 17:, 1] - 0.005)


def test_deterministic_fast_and_loadable():
    bh._right_rig.cache_clear()
    bh._builtin.cache_clear()
    start = time.perf_counter()
    a = builtin_hand("right")
    elapsed = time.perf_counter() - start
    assert elapsed < 5.0, elapsed
    v2, f2, *_ = build_surface()
    np.testing.assert_array_equal(a.v_template, v2)
    np.testing.assert_array_equal(a.faces, f2)
    assert load_hand("builtin", "right").num_verts == a.num_verts
    with pytest.raises(ValueError):
        builtin_hand("middle")


def test_jax_forward_matches_numpy():
    import jax

    model = builtin_hand("left")
    rng = np.random.default_rng(2)
    args = [rng.normal(size=(2, 3)), rng.normal(scale=0.5, size=(2, 45)), rng.normal(size=(2, 10)),
            rng.normal(size=(2, 3))]
    args = [a.astype(np.float32) for a in args]
    ref = model.forward(*args, dtype=np.float32)
    out = jax.jit(model.forward_jax)(*args)
    np.testing.assert_allclose(np.asarray(out.vertices), ref.vertices, atol=1e-5)


def test_jax_gradients_finite_at_flat_pose_and_match_finite_differences():
    import jax
    import jax.numpy as jnp

    model = builtin_hand("right", flat_hand_mean=True)
    weights = np.random.default_rng(3).normal(size=(model.num_verts, 3))

    def energy(hand_pose):
        out = model.forward_jax(jnp.zeros((1, 3)), hand_pose[None])
        return jnp.sum(out.vertices[0] * weights)

    grad = np.asarray(jax.jit(jax.grad(energy))(jnp.zeros(45, jnp.float32)))
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 1e-3
    eps = 1e-6
    for k in (0, 5, 38):  # index MCP x, index PIP z, thumb IP y
        e = np.zeros((1, 45))
        e[0, k] = eps
        hi = model.forward(np.zeros((1, 3)), e).vertices[0]
        lo = model.forward(np.zeros((1, 3)), -e).vertices[0]
        fd = np.sum((hi - lo) * weights) / (2 * eps)
        assert grad[k] == pytest.approx(fd, rel=1e-3, abs=1e-4)


def test_main_reports_an_unwritable_obj_in_one_line(tmp_path, capsys):
    from egophi.sim.hands.builtin import main

    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["--obj", str(blocker / "hand.obj")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write" in err[0]
    assert not (tmp_path / "file" / "hand.obj").exists()
