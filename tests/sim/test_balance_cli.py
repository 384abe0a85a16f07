"""`egophi-sim balance`, label schema 2 (round trip, schema-1 files still read), dynamics parts,
and the tangential arrows of `show`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egophi.sim import cli
from egophi.sim.equilibrium.dynamics import object_inertia, savgol
from egophi.sim.formats.label_schema import SCHEMA
from egophi.sim.formats.labels import read_labels, write_labels
from egophi.sim.formats.sequence import read_sequence, write_sequence
from egophi.sim.objects.load import load_template
from tests.sim.balance_cases import HALF, MASS, scenario, write_box


def test_box_inertia_closed_form_and_open_mesh_hull(tmp_path):
    a, b, c = 2 * HALF
    want = MASS / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    for open_mesh in (False, True):
        box = load_template(write_box(tmp_path / f"box{open_mesh}", open_mesh), name="box")
        inertia = object_inertia(box)
        np.testing.assert_allclose(inertia.mass, [MASS], rtol=1e-12)
        np.testing.assert_allclose(inertia.com[0], 0.0, atol=1e-12)
        np.testing.assert_allclose(inertia.inertia[0], want, rtol=1e-9, atol=1e-15)
        assert bool(inertia.closed[0]) is (not open_mesh)


def test_articulated_parts_share_the_mass_by_volume():
    from egophi.sim.objects.load import load_object

    obj = load_object("box_lid")
    inertia = object_inertia(obj)
    assert inertia.mass.shape == (2,) and abs(inertia.total_mass - obj.mass) < 1e-12
    assert inertia.closed.all() and (np.linalg.eigvalsh(inertia.inertia) > 0).all()


def test_savgol_is_exact_for_polynomials_with_gaps_and_ends():
    F, fps = 40, 30.0
    t = np.arange(F) / fps
    x = 0.3 + 0.5 * t - 1.5 * t ** 2 + 0.7 * t ** 3
    valid = np.ones(F, bool)
    valid[[0, 10, 11, 12, 25]] = False
    sg = savgol(F, fps, window=9, order=3, valid=valid)
    x_bad = np.where(valid, x, 1e3)  # garbage in invalid frames must not leak
    val, vel, acc = sg.apply(x_bad)
    ok = sg.ok
    assert not ok[[0, 10, 25]].any() and ok.sum() == F - 5
    np.testing.assert_allclose(val[ok], x[ok], atol=1e-9)
    np.testing.assert_allclose(vel[ok], (0.5 - 3 * t + 2.1 * t ** 2)[ok], atol=1e-8)
    np.testing.assert_allclose(acc[ok], (-3 + 4.2 * t)[ok], atol=1e-7)


def test_savgol_rejects_bad_settings():
    from egophi.sim.core.errors import InputError

    for kw in ({"window": 4}, {"order": 1}, {"order": 9}):
        with pytest.raises(InputError):
            savgol(20, 30.0, **{"window": 9, "order": 3, **kw})
    with pytest.raises(InputError, match="fps"):
        savgol(20, 0.0)


def test_labels_schema_2_round_trip_and_schema_1_still_reads(tmp_path):
    seq, lab = scenario(("+x", "-x"))
    F = seq.num_frames
    extra = {"left_force_eq": np.zeros((F, 9, 3)), "left_force_eq_normal": np.zeros((F, 9)),
             "left_force_eq_tangent": np.zeros((F, 9)), "eq_scale": np.arange(F, dtype=float),
             "eq_residual": np.full((F, 6), np.nan), "eq_wrench": np.ones((F, 6)),
             "eq_com": np.zeros((F, 3)), "eq_feasible": np.arange(F) % 2 == 0,
             "eq_status": (np.arange(F) % 5).astype(np.int8)}
    extra["left_force_eq"][2, 3] = [1.0, 2.0, 3.0]
    extra["left_force_eq_tangent"][2, 3] = 2.5
    path = write_labels(tmp_path / "l.npz", lab.replace(meta={"schema": SCHEMA}, extra=extra))
    back = read_labels(path)
    for k, v in extra.items():
        np.testing.assert_array_equal(back.extra[k], np.asarray(v).astype(back.extra[k].dtype))
    # a schema-1 file (the previous layout, no extras) still reads
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if not k.startswith(("left_eq", "eq_"))}
    old["layout"] = np.array("egophi-labels-sparse/1")
    old["meta"] = np.array(json.dumps({"schema": "egophi-labels/1"}))
    with open(tmp_path / "v1.npz", "wb") as fh:
        np.savez(fh, **old)
    v1 = read_labels(tmp_path / "v1.npz")
    assert v1.extra == {} and v1.meta["schema"] == "egophi-labels/1"
    np.testing.assert_array_equal(v1.left_force, back.left_force)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("balance")
    box_dir = write_box(root / "box")
    seq, lab = scenario(("+x", "-x"), velocity=(0.0, 0.0, 0.2))
    seq = seq.replace(object=str(box_dir))
    write_sequence(root / "sequences" / "s0.npz", seq)
    write_sequence(root / "nofps" / "s0.npz", seq.replace(fps=None))
    write_labels(root / "labels" / "s0.npz", lab)
    return root


def test_balance_cli_writes_schema_2_labels(workspace):
    argv = ["balance", "--labels", str(workspace / "labels"), "--sequence",
            str(workspace / "sequences"), "--out", str(workspace / "out"), "--no-progress",
            "--device", "cpu", "--x64"]
    assert cli.main(argv) == 0
    out = read_labels(workspace / "out" / "labels" / "s0.npz")
    assert out.meta["schema"] == SCHEMA and out.meta["equilibrium"]["mu"] == 0.5
    assert out.extra["eq_feasible"].all()
    total = -(out.extra["left_force_eq"].sum(1) + out.extra["right_force_eq"].sum(1))
    np.testing.assert_allclose(total[:, 2], MASS * 9.81, rtol=1e-4)
    assert cli.main(argv) == 0  # resumable: the finished output is skipped


def test_balance_cli_without_fps_is_a_one_line_error(workspace, capsys):
    rc = cli.main(["balance", "--labels", str(workspace / "labels"), "--sequence",
                   str(workspace / "nofps"), "--out", str(workspace / "out2"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "fps" in err[0] and "--fps" in err[0]
    assert not (workspace / "out2" / "labels" / "s0.npz").exists()


def test_balance_cli_mismatched_labels_is_an_error(workspace, tmp_path, capsys):
    seq = read_sequence(workspace / "sequences" / "s0.npz")
    _, lab = scenario(("+x", "-x"), frames=5)
    write_labels(tmp_path / "labels" / "s0.npz", lab)
    rc = cli.main(["balance", "--labels", str(tmp_path / "labels"), "--sequence",
                   str(workspace / "sequences"), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "frames" in err and seq.num_frames == 9


def test_show_draws_tangential_arrows(tmp_path):
    from PIL import Image

    from egophi.sim.core.camera import intrinsics
    from egophi.sim.datasets.show import show_frame

    K = intrinsics((224, 224))
    hv = np.array([[0.0, 0.0, 0.4], [0.01, 0.0, 0.4], [0.0, 0.01, 0.4]])
    meshes = {"right": (hv, np.array([[0, 1, 2]]), np.ones(3, bool), np.ones((3, 3)))}
    image = np.full((224, 224, 3), 90, np.uint8)
    plain = np.asarray(Image.open(show_frame(image, K, meshes, tmp_path / "a.png")).convert("RGB"))
    arrows = {"right": (hv, np.array([[0.0, 0.5, 0.0]] * 3))}
    drawn = np.asarray(Image.open(show_frame(image, K, meshes, tmp_path / "b.png", arrows=arrows)).convert("RGB"))
    teal = lambda im: ((im[..., 0] < 60) & (im[..., 1] > 130) & (im[..., 2] > 130)).sum()  # noqa: E731
    assert teal(drawn) > teal(plain) + 20
