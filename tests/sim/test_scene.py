"""build-scene: MJCF + manifest, hinge/pose parity, cache, label-neutral culling, CLI errors."""

import dataclasses
import json
import time
import types

import mujoco
import numpy as np
import pytest
import trimesh

from egophi.sim import cli
from egophi.sim.core.errors import InputError
from egophi.sim.core.rotation import axis_angle_to_matrix
from egophi.sim.physics.contact import ContactParams
from egophi.sim.scene.build import build_scene
from egophi.sim.scene.decompose import DecompositionSettings
from egophi.sim.scene.model import load_scene

FAST = DecompositionSettings(threshold=0.1, resolution=400, mcts_iterations=20, mcts_nodes=10,
                             mcts_max_depth=2)
TOL_POSE = 1e-6  # m


@dataclasses.dataclass(frozen=True)
class FakeObject:
    """Inline stand-in with the `ArticulatedObject` interface used by the scene builder."""

    name: str
    verts: np.ndarray
    faces: np.ndarray
    parts: np.ndarray
    axis: np.ndarray
    pivot: np.ndarray
    arti_range: np.ndarray
    mass: float
    source: str = "inline:ubox"

    @property
    def face_parts(self):
        return self.parts[self.faces[:, 0]]

    @property
    def num_parts(self):
        return int(self.parts.max()) + 1

    def part_transforms(self, arti, rot, trans):
        arti = np.asarray(arti, float)
        F = len(arti)
        out = np.broadcast_to(np.eye(4), (F, 2, 4, 4)).copy()
        R = axis_angle_to_matrix(np.asarray(rot, float))
        A = axis_angle_to_matrix(arti[:, None] * self.axis)
        out[:, 0, :3, :3], out[:, 0, :3, 3] = R, trans
        out[:, 1, :3, :3] = R @ A
        out[:, 1, :3, 3] = trans + np.einsum("fij,fj->fi", R, self.pivot - A @ self.pivot)
        return out

    def pose(self, arti, rot, trans):
        arti = np.asarray(arti, float)
        A = axis_angle_to_matrix(arti[:, None] * self.axis)
        v = np.broadcast_to(self.verts, (len(arti),) + self.verts.shape).copy()
        m = self.parts == 1
        v[:, m] = np.einsum("fij,fvj->fvi", A, v[:, m] - self.pivot) + self.pivot
        return np.einsum("fij,fvj->fvi", axis_angle_to_matrix(np.asarray(rot, float)), v) + trans[:, None]


def u_prism(scale=0.03, height=0.03):
    poly = np.array([(0, 0), (3, 0), (3, 2), (2, 2), (2, 1), (1, 1), (1, 2), (0, 2)], float) * scale
    caps = np.array([(0, 1, 4), (0, 4, 5), (1, 2, 3), (1, 3, 4), (0, 5, 6), (0, 6, 7)])
    n = len(poly)
    verts = np.concatenate([np.c_[poly, np.zeros(n)], np.c_[poly, np.full(n, height)]])
    faces = [caps[:, ::-1], caps + n] + [[(i, (i + 1) % n, (i + 1) % n + n), (i, (i + 1) % n + n, i + n)]
                                         for i in range(n)]
    return verts, np.concatenate([np.asarray(f) for f in faces]).astype(np.int64)


def ubox():
    """Concave U base (9 x 6 x 3 cm) with a 1 cm lid hinged along its back edge."""
    base_v, base_f = u_prism()
    lid = trimesh.creation.box((0.09, 0.06, 0.01))
    lid.apply_translation((0.045, 0.03, 0.0355))
    verts = np.concatenate([base_v, lid.vertices])
    faces = np.concatenate([base_f, np.asarray(lid.faces) + len(base_v)])
    parts = np.r_[np.zeros(len(base_v), np.int64), np.ones(len(lid.vertices), np.int64)]
    return FakeObject("ubox", verts, faces, parts, np.array([1.0, 0.0, 0.0]),
                      np.array([0.0, 0.06, 0.031]), np.array([0.0, 1.5]), 0.4)


def fake_hands(subdivisions=2):
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.03)
    h = types.SimpleNamespace(v_template=np.asarray(ico.vertices), faces=np.asarray(ico.faces))
    return {"left": h, "right": h}


def tiny_sequence(obj, frames=4, name="ubox", subdivisions=2, arti_max=0.3,
                  offset=(0.045, -0.03, 0.03), right_every=2):
    """Left hand hovering over the lid's front edge (at `offset` from the lid's centre); right
    hand far away, valid every `right_every`-th frame."""
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.03)
    rng = np.random.default_rng(0)
    arti = np.linspace(0.0, arti_max, frames)
    rot = rng.normal(scale=0.05, size=(frames, 3))
    trans = np.array([0.0, 0.0, 0.1]) + rng.normal(scale=0.002, size=(frames, 3))
    lid_top = obj.pose(arti, rot, trans)[:, obj.parts == 1].mean(1)
    left = lid_top[:, None] + np.asarray(offset) + ico.vertices[None]
    right = np.array([1.0, 1.0, 1.0]) + ico.vertices[None].repeat(frames, 0)
    return types.SimpleNamespace(
        object=name, object_arti=arti, object_rot=rot, object_trans=trans,
        left_verts=left, right_verts=right, left_faces=np.asarray(ico.faces),
        right_faces=np.asarray(ico.faces), left_valid=np.ones(frames, bool),
        right_valid=np.arange(frames) % right_every == 0, path=None)


def build(obj, out, cache, **kw):
    kw.setdefault("hands", fake_hands(1))  # 42 vertices a hand: MJX put_model is O(bodies^2)
    return build_scene(obj, out, decomposition=FAST, cache_dir=cache, progress=False,
                       quality_samples=800, **kw)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    obj = ubox()
    scene = build(obj, root / "ubox", root / "cache")
    return obj, scene, root


def _body(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def test_scene_files_compile_and_match_manifest(built):
    obj, scene, _ = built
    for f in ("scene.xml", "manifest.json", "arrays.npz"):
        assert (scene.root / f).is_file()
    model = mujoco.MjModel.from_xml_path(str(scene.root / "scene.xml"))
    m = json.loads((scene.root / "manifest.json").read_text())
    kept = [p for p in m["pieces"] if p["kept"]]
    n_spheres = sum(h["num_kept"] for h in m["hands"].values())
    assert model.ngeom == len(kept) + n_spheres == len(scene.piece_geom_ids) + n_spheres
    assert model.nbody == 1 + m["object"]["num_parts"] + n_spheres
    assert model.nmocap == n_spheres and model.nmesh == len(kept) >= 3  # the U is concave
    for p in kept:  # mesh files are relative to the scene directory
        assert (scene.root / "pieces" / p["file"]).is_file()
    assert [p["geom_id"] for p in kept] == scene.piece_geom_ids.tolist()
    for s in ("left", "right"):
        assert m["hands"][s]["geom_ids"] == scene.sphere_geom_ids[s].tolist()
        assert m["hands"][s]["kept_verts"] == scene.kept_verts[s].tolist()
    assert m["object_name"] == scene.object_name == "ubox"
    assert m["decomposition"]["cache_misses"] == 2
    # spheres: radius delta, touch only pieces, frictionless condim 1, direct solref
    sph = np.concatenate([scene.sphere_geom_ids[s] for s in ("left", "right")])
    pcs = scene.piece_geom_ids
    radius = m["params"]["sphere_radius_m"]
    assert radius == scene.sphere_radius == ContactParams().delta + m["params"]["broad_pad_m"]
    assert m["params"]["delta_m"] == ContactParams().delta and m["params"]["broad_pad_m"] >= 5e-4
    assert np.allclose(model.geom_size[sph, 0], radius)
    # explicit pairs: exactly the sphere-piece pairs, no contype/conaffinity pairs
    assert not model.geom_contype.any() and not model.geom_conaffinity.any()
    pairs = {(int(a), int(b)) for a, b in zip(model.pair_geom1, model.pair_geom2)}
    assert pairs == {(int(p), int(s_)) for p in pcs for s_ in sph} and model.npair == len(pairs)
    assert (model.geom_condim == 1).all() and (model.geom_solref < 0).all()
    assert np.allclose(model.opt.gravity, 0) and np.allclose(model.geom_margin, 0)
    K = -model.geom_solref[0, 0]
    assert K * m["params"]["solimp"][0] * obj.mass == pytest.approx(5000.0)
    # mocap ids and kept vertices line up with the bodies the names promise
    for s in ("left", "right"):
        for v, mid, gid in zip(scene.kept_verts[s], scene.mocap_ids[s], scene.sphere_geom_ids[s]):
            b = model.geom_bodyid[gid]
            assert model.body_mocapid[b] == mid and model.body(b).name == f"{s}_v{v:04d}"
    # MJX accepts it
    from mujoco import mjx

    mjx.put_model(model)


def test_hinge_and_qpos_for_reproduce_pose(built):
    obj, scene, _ = built
    model = scene.model
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object_hinge")
    assert model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
    np.testing.assert_allclose(model.jnt_axis[j], obj.axis)
    np.testing.assert_allclose(model.jnt_pos[j], obj.pivot)
    np.testing.assert_allclose(model.jnt_range[j], obj.arti_range)
    assert model.jnt_limited[j] and scene.hinge_qpos_adr == model.jnt_qposadr[j]
    rng = np.random.default_rng(3)
    arti = np.array([0.0, 0.4, 1.5, 1.1])
    rot = rng.normal(size=(4, 3))
    rot[0] = 0.0
    trans = rng.normal(scale=0.3, size=(4, 3))
    qpos = scene.qpos_for(arti, rot, trans)
    assert qpos.shape == (4, model.nq)
    posed = obj.pose(arti, rot, trans)
    data = mujoco.MjData(model)
    for f in range(4):
        data.qpos[:] = qpos[f]
        mujoco.mj_kinematics(model, data)
        for part, body in ((0, "object"), (1, "object_part1")):
            b = _body(model, body)
            x = obj.verts[obj.parts == part] @ data.xmat[b].reshape(3, 3).T + data.xpos[b]
            np.testing.assert_allclose(x, posed[f, obj.parts == part], atol=TOL_POSE)
        # the pieces follow their part: every piece vertex is where the part's transform puts
        # its template-frame OBJ vertex (MuJoCo re-centres meshes; the geom frame undoes it)
        for row, g in enumerate(scene.piece_geom_ids):
            part = int(scene.piece_part[row])
            assert model.geom_bodyid[g] == _body(model, ("object", "object_part1")[part])
            mesh_id = model.geom_dataid[g]
            a, n = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
            world = model.mesh_vert[a:a + n] @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            name = model.geom(g).name
            obj_v = np.array([line.split()[1:] for line in
                              (scene.root / "pieces" / f"{name}.obj").read_text().splitlines()
                              if line.startswith("v ")], float)
            T = obj.part_transforms(arti[f:f + 1], rot[f:f + 1], trans[f:f + 1])[0, part]
            expect = obj_v @ T[:3, :3].T + T[:3, 3]
            gap = np.linalg.norm(world[:, None] - expect[None], axis=-1).min(1)
            assert gap.max() < TOL_POSE


def test_piece_triangles_cover_the_true_faces_near_each_hull(built):
    obj, scene, _ = built
    pt = scene.piece_triangles
    assert pt.dtype == np.int32 and pt.shape[0] == len(scene.piece_geom_ids)
    fp = obj.face_parts
    model, data = scene.model, mujoco.MjData(scene.model)
    mujoco.mj_kinematics(model, data)
    for row, g in enumerate(scene.piece_geom_ids):
        tris = pt[row][pt[row] >= 0]
        assert len(tris) and (fp[tris] == scene.piece_part[row]).all()
        assert (pt[row][len(tris):] == -1).all()
        # every part face with a vertex inside this hull must be listed
        mesh_id = model.geom_dataid[g]
        a, n = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        local = model.mesh_vert[a:a + n] @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        hull = trimesh.Trimesh(local).convex_hull
        part_faces = np.flatnonzero(fp == scene.piece_part[row])
        centroids = obj.verts[obj.faces[part_faces]].mean(1)
        inside = hull.contains(centroids)
        assert set(part_faces[inside]) <= set(tris.tolist())
        # ... and every part face with a corner or centroid within the (padded) sphere radius
        # of the hull: a sphere touching the hull can need it
        from egophi.sim.physics.reference import reference_query

        samples = np.concatenate([obj.verts[obj.faces[part_faces]], centroids[:, None]], 1)
        d = np.asarray(reference_query(samples.reshape(-1, 3), np.asarray(hull.vertices),
                                       np.asarray(hull.faces)).dist).reshape(-1, 4)
        reach = d.min(1) <= scene.sphere_radius
        assert set(part_faces[reach]) <= set(tris.tolist())
        assert reach.sum() > inside.sum()  # the reach test is stronger than "inside"


def test_rebuild_hits_cache_and_is_faster(tmp_path):
    obj = ubox()
    settings = DecompositionSettings()  # the real default: the cache must pay for itself
    kw = dict(hands=fake_hands(), decomposition=settings, cache_dir=tmp_path / "cache",
              progress=False, quality_samples=800)
    t = time.perf_counter()
    build_scene(obj, tmp_path / "a", **kw)
    cold = time.perf_counter() - t
    t = time.perf_counter()
    again = build_scene(obj, tmp_path / "a", **kw)
    warm = time.perf_counter() - t
    dec = again.manifest["decomposition"]
    assert dec["cache_hits"] == 2 and dec["cache_misses"] == 0
    assert all(p["cache_hit"] for p in dec["parts"])
    # no speed ratio here (a timed unit test fails on a loaded machine): the hits above are the
    # check; `egophi-sim build-scene -v` logs both times
    assert warm < cold, (cold, warm)
    assert load_scene(tmp_path / "a", load_object=False).manifest["decomposition"]["cache_hits"] == 2


def _depths(scene, seq):
    """side -> (F, V) max over pieces of max(0, -dist), by C MuJoCo mj_forward."""
    model, data = scene.model, mujoco.MjData(scene.model)
    qpos = scene.qpos_for(seq.object_arti, seq.object_rot, seq.object_trans)
    F = len(qpos)
    out = {s: np.zeros((F, getattr(seq, f"{s}_verts").shape[1])) for s in ("left", "right")}
    owner = {}
    for s in ("left", "right"):
        for v, g in zip(scene.kept_verts[s], scene.sphere_geom_ids[s]):
            owner[int(g)] = (s, int(v))
    pieces = set(scene.piece_geom_ids.tolist())
    for f in range(F):
        data.qpos[:] = qpos[f]
        for s in ("left", "right"):
            verts = getattr(seq, f"{s}_verts")[f]
            data.mocap_pos[scene.mocap_ids[s]] = verts[scene.kept_verts[s]]
        mujoco.mj_forward(model, data)
        for c in data.contact[:data.ncon]:
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            sphere = g1 if g1 in owner else g2
            assert (g2 if sphere == g1 else g1) in pieces
            s, v = owner[sphere]
            valid = getattr(seq, f"{s}_valid")[f]
            if valid:
                out[s][f, v] = max(out[s][f, v], -float(c.dist))
    return out


def test_culling_is_label_neutral(tmp_path):
    obj = ubox()
    seq = tiny_sequence(obj)
    T = obj.part_transforms(seq.object_arti, seq.object_rot, seq.object_trans)  # fixture check
    lid = obj.verts[obj.parts == 1]
    np.testing.assert_allclose(lid @ T[:, 1, :3, :3].transpose(0, 2, 1) + T[:, 1, None, :3, 3],
                               obj.pose(seq.object_arti, seq.object_rot, seq.object_trans)[:, obj.parts == 1],
                               atol=1e-12)
    full = build(obj, tmp_path / "full", tmp_path / "cache", sequence=seq, cull=False)
    culled = build(obj, tmp_path / "culled", tmp_path / "cache", sequence=seq)
    c = culled.manifest["culling"]
    assert c["enabled"] and not full.manifest["culling"]["enabled"]
    assert c["vertices_kept"]["right"] == 0 and c["hands_kept"] == ["left"]  # far hand dropped
    assert 0 < c["vertices_kept"]["left"] < c["vertices_total"]["left"] == 162
    assert c["pieces_kept"] < c["pieces_total"]  # the U's far arm never comes near
    assert culled.model.ngeom == c["pieces_kept"] + c["vertices_kept"]["left"]
    d_full, d_cull = _depths(full, seq), _depths(culled, seq)
    assert d_full["left"].max() > 0.005  # the hand does touch the lid
    for s in ("left", "right"):
        kept = culled.kept_verts[s]
        dropped = np.setdiff1d(np.arange(d_full[s].shape[1]), kept)
        np.testing.assert_allclose(d_cull[s][:, kept], d_full[s][:, kept], atol=1e-9)
        assert (d_full[s][:, dropped] == 0).all()


def test_builtin_object_builds_in_mujoco_and_mjx(tmp_path):
    from mujoco import mjx

    from egophi.sim.objects.load import load_object

    scene = build_scene("box_lid", tmp_path / "box_lid", decomposition=FAST,
                        cache_dir=tmp_path / "cache", progress=False, quality_samples=800)
    obj = load_object("box_lid")
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "box_lid" / "scene.xml"))
    # With contype filtering MJX's put_model took ~32 s for these 1,271 bodies (a Python loop
    # over body pairs); explicit pairs make it linear in the pairs (~0.5 s).
    assert model.nbody == 1271 and model.npair == 1268 * len(scene.piece_geom_ids)
    t = time.perf_counter()
    mjx.put_model(model)
    assert time.perf_counter() - t < 10.0
    assert scene.num_hand_verts["left"] == scene.num_hand_verts["right"] > 0
    assert len(scene.kept_verts["right"]) == scene.num_hand_verts["right"]  # no culling
    arti, rot, trans = np.array([0.9]), np.array([[0.3, -0.2, 0.1]]), np.array([[0.1, 0.2, 0.3]])
    data = mujoco.MjData(model)
    data.qpos[:] = scene.qpos_for(arti, rot, trans)[0]
    mujoco.mj_kinematics(model, data)
    posed = obj.pose(arti, rot, trans)[0]
    for part, body in ((0, "object"), (1, "object_part1")):
        b = _body(model, body)
        x = obj.verts[obj.parts == part] @ data.xmat[b].reshape(3, 3).T + data.xpos[b]
        np.testing.assert_allclose(x, posed[obj.parts == part], atol=TOL_POSE)
    again = load_scene(tmp_path / "box_lid")
    assert again.object is not None and again.hinge_qpos_adr == scene.hinge_qpos_adr
    np.testing.assert_array_equal(again.piece_triangles, scene.piece_triangles)


@pytest.mark.slow
def test_every_builtin_object_builds(tmp_path):
    from mujoco import mjx

    from egophi.sim.objects.load import list_builtin_objects, load_object

    for name in list_builtin_objects():
        scene = build_scene(name, tmp_path / name, cache_dir=tmp_path / "cache", progress=False)
        mujoco.MjModel.from_xml_path(str(tmp_path / name / "scene.xml"))
        small = build_scene(name, tmp_path / f"{name}_small", hands=fake_hands(1),
                            cache_dir=tmp_path / "cache", progress=False)  # cached pieces
        assert small.manifest["decomposition"]["cache_misses"] == 0
        mjx.put_model(mujoco.MjModel.from_xml_path(str(tmp_path / f"{name}_small" / "scene.xml")))
        obj = load_object(name)
        assert (scene.hinge_qpos_adr is None) == (obj.num_parts == 1)
        for q in scene.manifest["decomposition"]["parts"]:
            assert q["hausdorff_true_to_hulls_mm"] < 10.0, (name, q)


def test_load_scene_rejects_non_scenes(built, tmp_path):
    _, scene, _ = built
    with pytest.raises(InputError, match="not found"):
        load_scene(tmp_path / "missing")
    with pytest.raises(InputError, match="not a scene directory"):
        load_scene(tmp_path)
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(scene.root, copy)
    assert load_scene(copy, load_object=False).model.ngeom == scene.model.ngeom  # movable
    (copy / "scene.xml").write_text((copy / "scene.xml").read_text() + "\n<!-- edited -->\n")
    with pytest.raises(InputError, match="changed since"):
        load_scene(copy, load_object=False)
    (copy / "manifest.json").write_text(json.dumps({"schema": "other"}))
    with pytest.raises(InputError, match="schema"):
        load_scene(copy, load_object=False)


def test_max_pairs_is_recorded(tmp_path):
    scene = build(ubox(), tmp_path / "s", tmp_path / "cache", max_pairs=7, max_contacts=50)
    model = scene.model
    names = [model.numeric(i).name for i in range(model.nnumeric)]
    assert names == ["max_geom_pairs", "max_contact_points"]
    assert scene.manifest["mjx"]["max_geom_pairs"] == 7
    with pytest.raises(InputError, match="max_pairs"):
        build(ubox(), tmp_path / "t", tmp_path / "cache", max_pairs=0)
    assert not (tmp_path / "t").exists()


# --------------------------------------------------------------------------- CLI


def _write_template(root, verts, faces, parts=None, meta=None):
    root.mkdir(parents=True)
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    (root / "mesh.obj").write_text("\n".join(lines) + "\n")
    (root / "object.json").write_text(json.dumps(meta or {"units": "m", "mass": 0.2}))
    if parts is not None:
        (root / "parts.json").write_text(json.dumps([int(p) for p in parts]))
    return root


def _cli(args, capsys):
    rc = cli.main(args)
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def test_cli_builds_a_template(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("EGOPHI_CACHE", str(tmp_path / "cache"))
    box = trimesh.creation.box((0.05, 0.04, 0.03))
    tpl = _write_template(tmp_path / "box", box.vertices, box.faces)
    rc = cli.main(["build-scene", "--object", str(tpl), "--out", str(tmp_path / "out"),
                   "--delta", "0.01", "--k", "2000", "--broad-pad", "0.001", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "spheres kept" in out and "cache hits 0/1" in out
    scene = load_scene(tmp_path / "out")
    assert scene.params.delta == 0.01 and scene.params.spring_constant == 2000
    assert scene.sphere_radius == pytest.approx(0.011) and "sphere radius 0.011 m" in out
    assert np.allclose(scene.model.geom_size[scene.sphere_geom_ids["left"], 0], 0.011)
    assert scene.hinge_qpos_adr is None and (tmp_path / "cache" / "coacd").is_dir()


@pytest.mark.parametrize("case, message", [
    ("unknown", "neither a built-in"), ("nan", "not finite"),
    ("sequence", "npz"), ("delta", "delta"), ("pad", "broad_pad")])
def test_cli_bad_inputs_are_one_line_errors(case, message, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("EGOPHI_CACHE", str(tmp_path / "cache"))
    box = trimesh.creation.box((0.05, 0.04, 0.03))
    verts, faces = np.array(box.vertices), np.array(box.faces)
    obj, extra = str(tmp_path / "box"), []
    if case == "unknown":
        obj = "no_such_object"
    elif case == "nan":
        verts[2] = np.nan
    elif case == "sequence":
        bad = tmp_path / "seq.npz"
        bad.write_bytes(b"not a zip file")
        extra = ["--sequence", str(bad)]
    elif case == "delta":
        extra = ["--delta", "-1"]
    elif case == "pad":
        extra = ["--broad-pad", "0.5"]  # more than delta
    if case != "unknown":
        _write_template(tmp_path / "box", verts, faces)
    out = tmp_path / "out"
    rc, err = _cli(["build-scene", "--object", obj, "--out", str(out), "--no-progress", *extra],
                   capsys)
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("egophi-sim: error: ") and message in err[0]
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]  # no temp dirs left


def test_sequence_of_another_object_is_refused(tmp_path):
    obj = ubox()
    seq = tiny_sequence(obj)
    seq.object = "cube"
    with pytest.raises(InputError, match="sequence is for object 'cube'"):
        build(obj, tmp_path / "s", tmp_path / "cache", sequence=seq)
    assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------- broad-phase pad


def test_auto_broad_pad_rounds_the_worst_miss_up():
    from egophi.sim.scene.build import auto_broad_pad

    assert auto_broad_pad([0.009, 0.02]) == pytest.approx(5e-4)  # at least one step
    assert auto_broad_pad([1.05, 0.2]) == pytest.approx(1.5e-3)
    assert auto_broad_pad([1.0]) == pytest.approx(1e-3)  # an exact multiple stays
    assert auto_broad_pad([]) == pytest.approx(5e-4)


def _missed_spot(obj, piece, delta, slack=3e-4):
    """A point within delta of the true surface of `obj` whose distance to the hull exceeds
    delta, where the hull misses the most material (sampled); and its exact hull distance."""
    from egophi.sim.physics.reference import reference_query

    mesh = trimesh.Trimesh(obj.verts, obj.faces, process=False)
    pts, face = trimesh.sample.sample_surface_even(mesh, 5000, seed=0)
    hull_v, hull_f = piece.verts, piece.faces.astype(np.int64)
    miss = np.asarray(reference_query(pts, hull_v, hull_f).dist)
    i = int(np.argmax(miss))
    x = pts[i] + mesh.face_normals[face[i]] * (delta - slack)
    s = float(reference_query(x[None], obj.verts, obj.faces).dist[0])
    hull = float(reference_query(x[None], hull_v, hull_f).dist[0])
    return x, s, hull, float(miss[i])


def _one_vertex_sequence(x, name="cylinder"):
    from egophi.sim.formats.sequence import Sequence

    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.01)
    verts = np.asarray(ico.vertices) + np.array([1.0, 1.0, 1.0])  # far from the object
    verts[0] = x  # except one vertex, at the missed spot
    z = np.zeros((1, 3))
    return Sequence(object=name, object_arti=np.zeros(1), object_rot=z, object_trans=z,
                    left_verts=verts[None].copy(), right_verts=verts[None] + 1.0,
                    left_faces=np.asarray(ico.faces), right_faces=np.asarray(ico.faces))


def _c_dist(scene, x):
    """C MuJoCo: min contact dist of left vertex 0's sphere (+inf without a contact)."""
    model, data = scene.model, mujoco.MjData(scene.model)
    data.qpos[:] = scene.qpos_for(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)))[0]
    if 0 not in scene.kept_verts["left"].tolist():
        return np.inf
    row = scene.kept_verts["left"].tolist().index(0)
    data.mocap_pos[scene.mocap_ids["left"][row]] = x
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
    g = int(scene.sphere_geom_ids["left"][row])
    return min([float(c.dist) for c in data.contact[:data.ncon] if g in c.geom] + [np.inf])


def test_broad_pad_catches_vertices_near_missed_material(tmp_path):
    """Cylinder: the 64-vertex hull misses ~1 mm between its vertices on the round side. A
    vertex 0.3 mm inside the zone there is > delta from the hull: only padding finds it."""
    from mujoco import mjx

    from egophi.sim.label.compute import compute_labels
    from egophi.sim.objects.load import load_object

    obj = load_object("cylinder")
    delta = ContactParams().delta
    padded = build_scene(obj, tmp_path / "pad", cache_dir=tmp_path / "cache", progress=False,
                         sequence=_one_vertex_sequence(obj.verts.mean(0)), quality_samples=800)
    p = padded.manifest["params"]
    assert p["broad_pad_auto"] and p["delta_m"] == delta and padded.params.delta == delta
    miss_mm = p["max_true_to_hull_miss_mm"]
    assert miss_mm > 0.5  # the fixture needs a hull that misses material
    assert p["broad_pad_m"] >= miss_mm * 1e-3 and p["broad_pad_m"] % 5e-4 < 1e-12
    assert padded.sphere_radius == pytest.approx(delta + p["broad_pad_m"]) == p["sphere_radius_m"]
    assert len(padded.piece_geom_ids) == 1
    piece_verts = np.array([line.split()[1:] for line in
                            (padded.root / "pieces" / "piece_000.obj").read_text().splitlines()
                            if line.startswith("v ")], float)
    from egophi.sim.scene.convex_hull import clean_hull

    x, s, hull, miss = _missed_spot(obj, clean_hull(piece_verts), delta)
    assert s < delta < hull < padded.sphere_radius, (s, hull, miss)  # fixture check
    seq = _one_vertex_sequence(x)
    kw = dict(cache_dir=tmp_path / "cache", progress=False, sequence=seq, quality_samples=800)
    padded = build_scene(obj, tmp_path / "pad", **kw)
    bare = build_scene(obj, tmp_path / "bare", broad_pad=0.0, **kw)
    assert bare.sphere_radius == delta and not bare.manifest["params"]["broad_pad_auto"]
    assert padded.kept_verts["left"].tolist() == [0]  # culling also reaches with the radius
    assert np.allclose(padded.model.geom_size[padded.sphere_geom_ids["left"], 0],
                       padded.sphere_radius)
    # broad phase: C MuJoCo and MJX see the vertex only with the padding
    assert _c_dist(padded, x) < 0 <= _c_dist(bare, x)
    m = mjx.put_model(padded.model)
    d = mjx.make_data(m)
    import jax
    import jax.numpy as jnp

    qpos = padded.qpos_for(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)))[0]
    d = d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype),
                  mocap_pos=d.mocap_pos.at[padded.mocap_ids["left"][0]].set(x))
    # jitted: op-by-op MJX on the CPU takes ~40 s here, the compile a few
    c = jax.jit(lambda d: mjx.collision(m, mjx.kinematics(m, d)))(d)._impl.contact
    assert float(np.min(c.dist)) < 0 and abs(float(np.min(c.dist)) - _c_dist(padded, x)) < 1e-4
    # labels through C MuJoCo's broad phase (the bench's `mujoco` peer): the padded scene's
    # finds the vertex, the bare one's misses it, and the exact candidate grid decides the
    # zone itself (no pad needed, nothing lost)
    from egophi.sim.bench.c_mujoco import label_sequence

    ref = compute_labels(seq, None, backend="reference", progress=False)
    lab, lab_meta = label_sequence(seq, padded, padded.params, progress=False)
    grid_lab, grid_meta = label_sequence(seq, bare, bare.params, progress=False)
    assert ref.left_dist[0, 0] == pytest.approx(s, abs=1e-6)  # in the zone (force 0: s > tau)
    np.testing.assert_allclose(lab["left_dist"][0], ref.left_dist[0], atol=1e-7)
    np.testing.assert_allclose(lab["left_force"][0], ref.left_force[0], atol=1e-4)
    assert lab_meta["engine_missed"] == 0
    np.testing.assert_allclose(grid_lab["left_dist"][0], ref.left_dist[0], atol=1e-7)
    assert grid_meta["engine_missed"] == 1


def test_explicit_pairs_match_contype_filtering(tmp_path):
    """Same contacts (C MuJoCo) from `<pair>`s as from contype/conaffinity, on random frames."""
    obj = ubox()
    scenes = {mode: build(obj, tmp_path / mode, tmp_path / "cache", pair_mode=mode)
              for mode in ("explicit", "contype")}
    e, c = scenes["explicit"].model, scenes["contype"].model
    n_sph = sum(len(v) for v in scenes["explicit"].kept_verts.values())
    assert e.npair == n_sph * len(scenes["explicit"].piece_geom_ids) and c.npair == 0
    assert not e.geom_contype.any() and not e.geom_conaffinity.any()
    assert (e.pair_dim == 1).all() and np.allclose(e.pair_solref, c.geom_solref[0])
    assert np.allclose(e.pair_solimp, c.geom_solimp[0]) and not e.pair_margin.any()
    assert scenes["explicit"].manifest["mjx"]["pair_mode"] == "explicit"
    rng = np.random.default_rng(0)
    total = 0
    for f in range(6):
        pts = obj.verts.mean(0) + rng.uniform(-0.07, 0.07, (n_sph, 3))
        qpos = scenes["explicit"].qpos_for(np.array([0.3 * f]), np.zeros((1, 3)),
                                           np.zeros((1, 3)))[0]
        found = {}
        for mode, scene in scenes.items():
            data = mujoco.MjData(scene.model)
            data.qpos[:] = qpos
            ids = np.concatenate([scene.mocap_ids[s] for s in ("left", "right")])
            data.mocap_pos[ids] = pts
            mujoco.mj_kinematics(scene.model, data)
            mujoco.mj_collision(scene.model, data)
            found[mode] = {tuple(sorted(map(int, k.geom))): round(float(k.dist), 9)
                           for k in data.contact[:data.ncon]}
        assert found["explicit"] == found["contype"]
        total += sum(d < 0 for d in found["explicit"].values())
    assert total > 20  # the frames do touch
    with pytest.raises(InputError, match="pair_mode"):
        build(obj, tmp_path / "x", tmp_path / "cache", pair_mode="bodies")
    with pytest.raises(InputError, match="broad_pad"):
        build(obj, tmp_path / "x", tmp_path / "cache", broad_pad=-1e-3)
