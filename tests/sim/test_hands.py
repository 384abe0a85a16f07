"""MANO-layout loading and skinning, checked against an independent float64 reference."""

import dataclasses
import math
import pickle
import sys

import numpy as np
import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.datasets.fixtures.mano import (
    mano_fixture_arrays,
    write_mano_fixture,
    write_mano_pickle,
)
from egophi.sim.hands.load import load_hand
from egophi.sim.hands.mano import load_mano
from egophi.sim.hands.model import MANO_TIP_VERTEX_IDS, HandModel

_EXACT = 1e-10  # numpy float64 vs the reference (metres)
_F32 = 1e-5  # JAX float32 vs numpy float32 (metres)
_MIRROR = np.array([-1.0, 1.0, 1.0])
_AA_MIRROR = np.tile([1.0, -1.0, -1.0], 15)


# --------------------------------------------------------------------------- reference


def _rodrigues(v):
    theta = math.sqrt(float(v @ v))
    k = v / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * kx @ kx


def _reference(arrs, go, hp, betas, transl, use_pca, ncomps, flat, fix_left):
    """smplx's MANO forward written out with loops over samples and joints."""
    shapedirs = arrs["shapedirs"].copy()
    if fix_left:
        shapedirs[:, 0, :] *= -1
    parents = arrs["kintree_table"][0].astype(np.int64)
    verts_out, joints_out = [], []
    for b in range(go.shape[0]):
        pose = hp[b] @ arrs["hands_components"][:ncomps] if use_pca and ncomps != 45 else hp[b]
        if not flat:
            pose = pose + arrs["hands_mean"]
        full = np.concatenate([go[b], pose])
        v = arrs["v_template"] + np.tensordot(shapedirs[:, :, : len(betas[b])], betas[b], axes=1)
        joints = arrs["J_regressor"] @ v
        rots = [_rodrigues(full[3 * j: 3 * j + 3]) for j in range(16)]
        v_posed = v.copy()
        for j in range(1, 16):
            for r in range(3):
                for c in range(3):
                    coef = rots[j][r, c] - (1.0 if r == c else 0.0)
                    v_posed += coef * arrs["posedirs"][:, :, (j - 1) * 9 + 3 * r + c]
        world = [None] * 16
        for j in range(16):
            local = np.eye(4)
            local[:3, :3] = rots[j]
            local[:3, 3] = joints[j] - (joints[parents[j]] if j > 0 else 0.0)
            world[j] = local if j == 0 else world[parents[j]] @ local
        skin = []
        for j in range(16):
            unrest = np.eye(4)
            unrest[:3, 3] = -joints[j]
            skin.append(world[j] @ unrest)
        blended = np.einsum("vj,jab->vab", arrs["weights"], np.array(skin))
        vh = np.concatenate([v_posed, np.ones((len(v_posed), 1))], axis=1)
        verts = np.einsum("vab,vb->va", blended, vh)[:, :3]
        posed_joints = np.array([world[j][:3, 3] for j in range(16)])
        joints21 = np.concatenate([posed_joints, verts[MANO_TIP_VERTEX_IDS]])
        verts_out.append(verts + transl[b])
        joints_out.append(joints21 + transl[b])
    return np.array(verts_out), np.array(joints_out)


def _params(batch, seed, ncomps=45):
    rng = np.random.default_rng(seed)
    return (rng.normal(scale=0.8, size=(batch, 3)), rng.normal(scale=0.6, size=(batch, ncomps)),
            rng.normal(size=(batch, 10)), rng.normal(scale=0.2, size=(batch, 3)))


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mano")
    write_mano_fixture(d / "MANO_RIGHT.pkl", side="right", seed=3)
    write_mano_fixture(d / "MANO_LEFT.pkl", side="left", seed=3)
    return d


# ------------------------------------------------------------------------------ skinning


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("use_pca,ncomps", [(False, 45), (True, 12)])
@pytest.mark.parametrize("flat", [False, True])
def test_forward_matches_reference(mano_dir, side, use_pca, ncomps, flat):
    model = load_mano(mano_dir / f"MANO_{side.upper()}.pkl", use_pca=use_pca,
                      num_pca_comps=ncomps, flat_hand_mean=flat)
    arrs = mano_fixture_arrays(side, seed=3)
    go, hp, betas, transl = _params(2, seed=hash((side, use_pca, flat)) % 1000, ncomps=ncomps)
    out = model.forward(go, hp, betas, transl)
    ref_v, ref_j = _reference(arrs, go, hp, betas, transl, use_pca, ncomps, flat,
                              fix_left=side == "left")
    assert out.vertices.shape == (2, 778, 3) and out.joints.shape == (2, 21, 3)
    np.testing.assert_allclose(out.vertices, ref_v, atol=_EXACT, rtol=0)
    np.testing.assert_allclose(out.joints, ref_j, atol=_EXACT, rtol=0)


def test_fewer_betas_and_defaults(mano_dir):
    model = load_mano(mano_dir / "MANO_RIGHT.pkl")
    go, hp, betas, _ = _params(2, seed=7)
    full = model.forward(go, hp, np.concatenate([betas[:, :4], np.zeros((2, 6))], 1))
    short = model.forward(go, hp, betas[:, :4])
    np.testing.assert_allclose(short.vertices, full.vertices, atol=1e-14)
    none = model.forward(None, hp)
    np.testing.assert_allclose(none.vertices, model.forward(np.zeros((2, 3)), hp, None).vertices)
    with pytest.raises(ValueError, match="hand_pose"):
        model.forward(go, hp[:, :40])
    with pytest.raises(ValueError, match="betas"):
        model.forward(go, hp, np.zeros((2, 11)))


def test_pca_with_45_components_is_axis_angle_as_in_smplx(mano_dir):
    model = load_mano(mano_dir / "MANO_RIGHT.pkl", use_pca=True, num_pca_comps=45)
    assert not model.pca_active and model.hand_pose_dim == 45
    plain = load_mano(mano_dir / "MANO_RIGHT.pkl")
    go, hp, _, _ = _params(1, seed=9)
    np.testing.assert_allclose(model.forward(go, hp).vertices, plain.forward(go, hp).vertices)


def test_left_is_exact_mirror_of_right_after_shapedirs_fix(mano_dir):
    right = load_mano(mano_dir / "MANO_RIGHT.pkl")
    left = load_mano(mano_dir / "MANO_LEFT.pkl")
    go, hp, betas, transl = _params(3, seed=11)
    r = right.forward(go, hp, betas, transl)
    ll = left.forward(go * _AA_MIRROR[:3], hp * _AA_MIRROR, betas, transl * _MIRROR)
    np.testing.assert_allclose(ll.vertices, r.vertices * _MIRROR, atol=_EXACT)
    np.testing.assert_allclose(ll.joints, r.joints * _MIRROR, atol=_EXACT)


def test_left_fix_rules(tmp_path, mano_dir):
    raw = mano_fixture_arrays("left", seed=3)["shapedirs"]
    # Rule 1: the right file beside it decides.
    sibling = load_mano(mano_dir / "MANO_LEFT.pkl")
    np.testing.assert_allclose(sibling.shapedirs[:, 0], -raw[:, 0])
    # Rule 2: alone, the geometry decides.
    alone = write_mano_fixture(tmp_path / "alone" / "MANO_LEFT.pkl", side="left", seed=3)
    np.testing.assert_allclose(load_mano(alone).shapedirs[:, 0], -raw[:, 0])
    # Already-correct left files are left alone by both rules.
    good_dir = tmp_path / "good"
    write_mano_fixture(good_dir / "MANO_RIGHT.pkl", side="right", seed=3)
    good = write_mano_fixture(good_dir / "MANO_LEFT.pkl", side="left", seed=3,
                              left_shapedirs_bug=False)
    np.testing.assert_allclose(load_mano(good).shapedirs[:, 0], -raw[:, 0])
    lone_good = write_mano_fixture(tmp_path / "lg" / "MANO_LEFT.pkl", side="left", seed=3,
                                   left_shapedirs_bug=False)
    np.testing.assert_allclose(load_mano(lone_good).shapedirs[:, 0], -raw[:, 0])
    # Explicit override; never applied to right models.
    np.testing.assert_allclose(load_mano(alone, fix_left_shapedirs=False).shapedirs[:, 0],
                               raw[:, 0])
    right_raw = mano_fixture_arrays("right", seed=3)["shapedirs"]
    np.testing.assert_allclose(
        load_mano(mano_dir / "MANO_RIGHT.pkl", fix_left_shapedirs=True).shapedirs, right_raw)


@pytest.mark.parametrize("side,use_pca,ncomps", [("right", False, 45), ("left", True, 9)])
def test_jax_matches_numpy_float32(mano_dir, side, use_pca, ncomps):
    import jax

    model = load_mano(mano_dir / f"MANO_{side.upper()}.pkl", use_pca=use_pca,
                      num_pca_comps=ncomps)
    go, hp, betas, transl = [a.astype(np.float32) for a in _params(4, seed=5, ncomps=ncomps)]
    ref = model.forward(go, hp, betas, transl, dtype=np.float32)
    assert ref.vertices.dtype == np.float32
    fn = jax.jit(lambda g, h, b, t, m=model: m.forward_jax(g, h, b, t))
    out = fn(go, hp, betas, transl)
    np.testing.assert_allclose(np.asarray(out.vertices), ref.vertices, atol=_F32, rtol=0)
    np.testing.assert_allclose(np.asarray(out.joints), ref.joints, atol=_F32, rtol=0)


# ------------------------------------------------------------------------------- loading


def test_chumpy_objects_load_without_chumpy(tmp_path):
    path = write_mano_fixture(tmp_path / "MANO_RIGHT.pkl", seed=1, with_chumpy=True)
    raw = path.read_bytes()
    assert b"chumpy.ch" in raw and b"Ch" in raw and b"scipy.sparse" in raw
    assert "chumpy" not in sys.modules and "chumpy.ch" not in sys.modules
    with pytest.raises(ModuleNotFoundError):
        pickle.loads(raw, encoding="latin1")  # the plain unpickler needs chumpy
    plain = write_mano_fixture(tmp_path / "plain" / "MANO_RIGHT.pkl", seed=1, with_chumpy=False)
    a, b = load_mano(path), load_mano(plain)
    arrs = mano_fixture_arrays("right", seed=1)
    for key in ("shapedirs", "posedirs", "J_regressor", "v_template"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        np.testing.assert_array_equal(getattr(a, key), arrs[key])
    assert a.faces.shape == (1538, 3) and a.faces.dtype == np.int64
    assert list(a.parents) == [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
    np.testing.assert_array_equal(a.tip_vertex_ids, [744, 320, 443, 554, 671])
    assert a.side == "right" and isinstance(a, HandModel)
    # Protocol 0 (copyreg._reconstructor instead of NEWOBJ) reads the same.
    old = write_mano_pickle(tmp_path / "p0" / "MANO_RIGHT.pkl", arrs, protocol=0)
    assert b"copy_reg" in old.read_bytes() or b"copyreg" in old.read_bytes()
    np.testing.assert_array_equal(load_mano(old).shapedirs, a.shapedirs)


def test_fixture_mesh_is_valid_and_other_vertex_counts_load(tmp_path):
    import trimesh

    arrs = mano_fixture_arrays("right", seed=0)
    mesh = trimesh.Trimesh(arrs["v_template"], arrs["f"].astype(np.int64), process=False)
    assert mesh.is_winding_consistent and len(mesh.faces) == 1538
    np.testing.assert_allclose(arrs["weights"].sum(1), 1.0)
    small = load_mano(write_mano_fixture(tmp_path / "MANO_RIGHT.pkl", num_verts=300))
    assert small.num_verts == 300 and small.faces.shape == (2 * 300 - 18, 3)
    assert len(set(small.tip_vertex_ids.tolist())) == 5
    assert small.forward(np.zeros((1, 3)), np.zeros((1, 45))).vertices.shape == (1, 300, 3)


def _bad(tmp_path, name, **changes):
    arrs = mano_fixture_arrays("right", seed=2)
    for key, value in changes.items():
        if value is None:
            del arrs[key]
        else:
            arrs[key] = value
    return write_mano_pickle(tmp_path / name, arrs)


def test_bad_pickles_raise_input_error_naming_file_and_key(tmp_path):
    arrs = mano_fixture_arrays("right", seed=2)
    cases = {
        "missing.pkl": ({"posedirs": None}, "posedirs"),
        "shape.pkl": ({"shapedirs": arrs["shapedirs"][:, :2]}, "shapedirs"),
        "weights.pkl": ({"weights": arrs["weights"][:100]}, "weights"),
        "nan.pkl": ({"v_template": np.where(np.arange(778)[:, None] == 5, np.nan,
                                            arrs["v_template"])}, "v_template"),
        "nan_sd.pkl": ({"shapedirs": arrs["shapedirs"] * np.nan}, "shapedirs"),
        "faces.pkl": ({"f": arrs["f"] + 10_000}, "faces"),
        "kintree.pkl": ({"kintree_table": arrs["kintree_table"][:, :10]}, "kintree_table"),
        "obj.pkl": ({"hands_mean": "not an array"}, "hands_mean"),
    }
    for name, (changes, key) in cases.items():
        path = _bad(tmp_path, name, **changes)
        with pytest.raises(InputError) as err:
            load_mano(path)
        assert name in str(err.value) and key in str(err.value), str(err.value)
    good = write_mano_fixture(tmp_path / "good.pkl")
    truncated = tmp_path / "MANO_RIGHT_truncated.pkl"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    not_dict = tmp_path / "list.pkl"
    not_dict.write_bytes(pickle.dumps([1, 2, 3], protocol=2))
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(b"cos\nsystem\n(S'echo hacked'\ntR.")
    for path in (truncated, not_dict, evil, tmp_path / "absent.pkl"):
        with pytest.raises(InputError) as err:
            load_mano(path)
        assert path.name in str(err.value)


def test_load_hand_specs(mano_dir, tmp_path):
    right = load_hand(mano_dir, side="right")
    left = load_hand(mano_dir, side="left", flat_hand_mean=True)
    assert (right.side, left.side, left.flat_hand_mean) == ("right", "left", True)
    assert load_hand(mano_dir / "MANO_LEFT.pkl", side="left").side == "left"
    assert load_hand("builtin", side="left").name == "builtin"
    with pytest.raises(InputError, match="left hand model"):
        load_hand(mano_dir / "MANO_LEFT.pkl", side="right")
    with pytest.raises(InputError, match="MANO_RIGHT.pkl"):
        load_hand(tmp_path, side="right")
    with pytest.raises(InputError):
        load_hand(tmp_path / "hand.obj")
    with pytest.raises(InputError):
        load_hand("builtin", side="middle")
    # Side from geometry when the file name does not say.
    plain = write_mano_fixture(tmp_path / "hand_a.pkl", side="left", seed=4)
    assert load_mano(plain).side == "left"
    assert load_mano(plain, side="left").side == "left"


def test_model_is_frozen(mano_dir):
    model = load_mano(mano_dir / "MANO_RIGHT.pkl")
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.use_pca = True
    with pytest.raises(ValueError):
        model.v_template[0, 0] = 1.0
    assert model.replace(use_pca=True, num_pca_comps=6).hand_pose_dim == 6
    with pytest.raises(ValueError):
        model.replace(num_pca_comps=46)
