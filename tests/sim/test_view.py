"""`egophi-sim view` without a browser: colours and arrows, the sources, bad input, the server's
lifecycle (HTTP answer, Ctrl-C, port in use) and the rerun export read back with rerun's reader."""

from __future__ import annotations

import shutil
import socket
import sys
import urllib.request

import numpy as np
import pytest

from egophi.sim.cli import main
from egophi.sim.view import colors as C
from egophi.sim.view.source import open_source
from tests.sim.view_server import free_port, running_viewer


def _cli(capsys, *argv) -> tuple[int, list[str]]:
    rc = main(["view", *[str(a) for a in argv]])
    return rc, capsys.readouterr().err.strip().splitlines()


# ---- pure: colours, arrows -------------------------------------------------------------------

def test_vertex_colors_follow_the_labels():
    contact = np.array([0.0, 1.0, 0.7, 0.2])
    rgb = C.vertex_colors("contact", "object", 4, contact=contact, scale=C.contact_scale())
    assert (rgb[[1, 2]] == C.CONTACT_RGB).all() and (rgb[[0, 3]] == C.BASE_RGB["object"]).all()
    force = np.array([[0, 0, 0], [0, 0, 50.0], [30, 40, 0], [0, 0, 100.0]])
    rgb = C.vertex_colors("force", "left", 4, force=force, scale=C.force_scale(100.0))
    assert (rgb[0] == C.NO_VALUE_RGB).all()
    assert (rgb[1] == rgb[2]).all(), "equal magnitudes (50 N) must get equal colours"
    assert (rgb[3] == C.colorbar_rgb(C.force_scale(100.0))[0, -1]).all(), "top of the bar"
    dist = np.array([np.inf, -0.02, 0.0, 0.02])
    rgb = C.vertex_colors("distance", "right", 4, dist=dist, scale=C.distance_scale(0.02))
    assert (rgb[0] == C.NO_VALUE_RGB).all() and rgb[1, 2] > rgb[1, 0] and rgb[3, 0] > rgb[3, 2]
    assert (rgb[2] == 245).all()  # white at the surface
    assert C.distance_scale(0.02).unit == "mm" and C.force_scale(3.0).unit == "N"


def test_arrows_have_the_stated_length_and_split_exactly():
    pts = np.zeros((3, 3))
    vec = np.array([[0, 0, 10.0], [0, 0, 0], [3, 4, 0]])
    seg = C.arrow_segments(pts, vec, metres_per_newton=0.001)
    assert seg.shape == (2, 2, 3)  # the zero force has no arrow
    np.testing.assert_allclose(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1), [0.010, 0.005],
                               rtol=1e-6)
    f = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    n = C.unit_directions(np.array([[0, 0, 5.0], [0, 0, 0]]))
    fn, ft = C.split_normal_tangent(f, n)
    np.testing.assert_allclose(fn + ft, f)
    np.testing.assert_allclose(fn[0], [0, 0, 3.0])
    assert abs(np.dot(ft[0], n[0])) < 1e-12 and not fn[1].any()


def test_glb_is_valid_gltf(tmp_path):
    import trimesh

    from egophi.sim.view.glb import glb_bytes

    mesh = trimesh.creation.icosphere(1)
    rgba = np.tile(np.array([217, 26, 26, 255], np.uint8), (len(mesh.vertices), 1))
    scene = trimesh.load(trimesh.util.wrap_as_stream(glb_bytes(mesh.vertices, mesh.faces, rgba)),
                         file_type="glb", process=False)
    got = next(iter(scene.geometry.values()))
    np.testing.assert_allclose(got.vertices, mesh.vertices, atol=1e-6)
    assert (got.faces == mesh.faces).all()


# ---- sources --------------------------------------------------------------------------------

def test_sources_dataset_sequence_labels_and_scene(synthetic_dataset, tmp_path):
    from egophi.sim.formats.labels import read_labels

    data = synthetic_dataset(num_sequences=2, num_frames=6)
    src = open_source(data)
    assert src.names == ["seq00", "seq01"]
    seq = src.load("seq00")
    lab = read_labels(data / "labels" / "seq00.npz")
    f = seq.frame(3)
    assert set(f.meshes) <= {"left", "right", "object"} and f.cam2world is not None
    np.testing.assert_array_equal(f.meshes["object"].contact, lab.object_contact[3])
    np.testing.assert_array_equal(f.meshes["left"].force, lab.left_force[3])
    assert f.image_path is not None and f.image_path.is_file()
    # A sequence file finds its labels in the dataset; a label file finds its sequence.
    for path in (data / "sequences" / "seq01.npz", data / "labels" / "seq01.npz"):
        one = open_source(path)
        got = one.load(one.names[0]).frame(2).meshes["object"].contact
        np.testing.assert_array_equal(got, read_labels(data / "labels" / "seq01.npz").object_contact[2])
    # A scene directory: its object at rest.
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "manifest.json").write_text('{"object_name": "ball", "object_source": "%s"}'
                                         % (data / "objects" / "ball"))
    s = open_source(scene)
    assert len(s.load(s.names[0]).frame(0).meshes["object"].verts) > 0


def test_mismatched_labels_and_missing_files_exit_2(synthetic_dataset, tmp_path, capsys):
    data = synthetic_dataset(num_sequences=2, num_frames=6)
    short = tmp_path / "short"
    from egophi.learn.testing import write_synthetic_dataset

    write_synthetic_dataset(short, num_sequences=2, num_frames=4)
    cases = [
        ((tmp_path / "nope.npz",), "nope.npz: file not found"),
        ((data / "sequences" / "seq00.npz", "--labels", short / "labels" / "seq00.npz"),
         "4 frames, but the sequence"),
        ((tmp_path,), "not a dataset"),
        ((data, "--sequence", "seq99"), "no sequence 'seq99'"),
        ((data, "--frame", 99), "frame 99 out of range"),
        ((data, "--export", tmp_path / "x.glb"), "FILE.rrd"),
        ((data, "--export", tmp_path / "x.rrd", "--forces", "equilibrium"), "no equilibrium"),
        ((data, "--forces", "equilibrium"), "no equilibrium"),
    ]
    for argv, want in cases:
        rc, err = _cli(capsys, *argv, "--port", free_port())
        assert rc == 2 and len(err) == 1 and want in err[0], (argv, err)
        assert err[0].startswith("egophi-sim: error: ")
    assert not (tmp_path / "x.glb").exists() and not (tmp_path / "x.rrd").exists()


def test_missing_extra_is_one_line(synthetic_dataset, capsys, monkeypatch):
    data = synthetic_dataset(num_sequences=2, num_frames=6)
    monkeypatch.setitem(sys.modules, "viser", None)
    rc, err = _cli(capsys, data, "--port", free_port())
    assert rc == 2 and len(err) == 1 and "egophi[view]" in err[0], err


def test_port_in_use_is_named(synthetic_dataset, capsys):
    data = synthetic_dataset(num_sequences=2, num_frames=6)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        rc, err = _cli(capsys, data, "--port", port)
    assert rc == 2 and len(err) == 1 and f"port {port}" in err[0] and "in use" in err[0], err


def test_server_answers_and_stops_on_ctrl_c(synthetic_dataset):
    pytest.importorskip("viser", reason="the 'view' extra is not installed")
    data = synthetic_dataset(num_sequences=2, num_frames=6)
    with running_viewer([str(data), "--port", str(free_port())]) as viewer:
        assert viewer.url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(viewer.url, timeout=20) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        rc, err = viewer.interrupt()
    assert rc == 130 and err.strip().splitlines() == [
        "egophi-sim: interrupted: the viewer stopped (it writes nothing)"], err


# ---- export ---------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["contact", "force"])
def test_export_reads_back_with_rerun(synthetic_dataset, tmp_path, capsys, mode):
    pytest.importorskip("rerun", reason="the 'view' extra is not installed")
    from egophi.sim.formats.labels import read_labels
    from egophi.sim.view.export import read_rrd_meshes

    data = synthetic_dataset(num_sequences=2, num_frames=6)
    out = tmp_path / "seq00.rrd"
    rc = main(["view", str(data), "--sequence", "seq00", "--export", str(out), "--color", mode])
    assert rc == 0 and out.is_file() and "6 frame(s)" in capsys.readouterr().out
    assert not list(tmp_path.glob("*.tmp*")), "a temporary file was left behind"
    meshes = read_rrd_meshes(out)
    lab = read_labels(data / "labels" / "seq00.npz")
    obj = meshes["world/object"]
    assert [f for f, _ in obj] == list(range(6))
    top = open_source(data).load("seq00").max_force
    for f, rgb in obj:
        want = C.vertex_colors(mode, "object", len(rgb), contact=lab.object_contact[f],
                               force=lab.object_force[f], scale=(C.force_scale(top) if mode == "force"
                                                                 else C.contact_scale()))
        np.testing.assert_array_equal(rgb, want)
    assert any((rgb == C.CONTACT_RGB).all(1).any() for _, rgb in obj) or mode == "force"
    assert len(meshes["world/left_hand"]) >= 1


def test_equilibrium_arrows_split_into_normal_and_tangential(synthetic_dataset, tmp_path, capsys):
    """Schema-2 labels with f_eq = 0.5 penalty + t (t ⟂ penalty): the normal arrows are exactly
    0.5 penalty, the tangential ones t; --forces equilibrium exports them."""
    from egophi.sim.formats.labels import read_labels, write_labels
    from egophi.sim.view.colors import arrows_of

    data = tmp_path / "data"
    shutil.copytree(synthetic_dataset(num_sequences=2, num_frames=6), data)
    path = data / "labels" / "seq00.npz"
    lab = read_labels(path)
    extra = {}
    for side in ("left", "right"):
        pen = lab.hand(side)[0].astype(np.float64)
        t = np.cross(pen, [0.0, 0.0, 1.0])  # perpendicular to the penalty force
        extra[f"{side}_force_eq"] = (0.5 * pen + 0.1 * t).astype(np.float32)
        extra[f"{side}_force_eq_normal"] = 0.5 * np.linalg.norm(pen, axis=-1).astype(np.float32)
        extra[f"{side}_force_eq_tangent"] = 0.1 * np.linalg.norm(t, axis=-1).astype(np.float32)
    extra["eq_status"] = np.zeros(lab.num_frames, np.int8)
    extra["eq_wrench"] = np.zeros((lab.num_frames, 6), np.float32)
    write_labels(path, lab.replace(extra=extra))
    d = open_source(data).load("seq00")
    assert d.has_equilibrium
    i = int(np.argmax([lab.left_contact[k].sum() + lab.right_contact[k].sum()
                       for k in range(lab.num_frames)]))
    f = d.frame(i)
    arrows = arrows_of(f.meshes, "equilibrium")
    pen = np.concatenate([lab.hand(s)[0][i] for s in ("left", "right") if s in f.meshes])
    eq = np.concatenate([extra[f"{s}_force_eq"][i] for s in ("left", "right") if s in f.meshes])
    np.testing.assert_allclose(arrows["eq_normal"][1], 0.5 * pen, atol=1e-3)
    np.testing.assert_allclose(arrows["eq_tangent"][1], eq - 0.5 * pen, atol=1e-3)
    assert "hand" not in arrows and "equilibrium: balanced" in "\n".join(f.text)
    pytest.importorskip("rerun", reason="the 'view' extra is not installed")
    out = tmp_path / "eq.rrd"
    assert main(["view", str(data), "--export", str(out), "--forces", "equilibrium"]) == 0
    from rerun.chunk import RrdReader

    drawn = {c.entity_path for c in RrdReader(str(out)).stream().to_chunks()
             if any(n.endswith("vectors") for n in c.to_record_batch().schema.names)}
    assert {"/world/arrows/eq_normal", "/world/arrows/eq_tangent"} <= drawn, drawn
    assert "/world/arrows/hand" not in drawn, drawn


def test_play_advances_frames_at_the_fps(synthetic_dataset):
    """The play button steps the frame slider at the fps field's rate and redraws each frame."""
    pytest.importorskip("viser", reason="the 'view' extra is not installed")
    import time

    from egophi.sim.view.app import Viewer

    data = synthetic_dataset(num_sequences=2, num_frames=6)
    viewer = Viewer(open_source(data), port=free_port())
    try:
        viewer.start()
        viewer.g_fps.value = 10.0
        drawn, frame = viewer._drawn, int(viewer.g_frame.value)
        viewer._toggle_play()
        assert viewer.g_play.label == "pause"
        time.sleep(1.0)
        viewer._toggle_play()
        time.sleep(0.15)  # a step already under way may finish
        steps = viewer._drawn - drawn
        assert 4 <= steps <= 13, f"{steps} frames drawn in 1 s at 10 fps"
        assert int(viewer.g_frame.value) == (frame + steps) % 6
        time.sleep(0.4)
        assert viewer._drawn - drawn == steps, "pause did not stop the player"
    finally:
        viewer.stop()
