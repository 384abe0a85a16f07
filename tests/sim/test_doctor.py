"""`egophi-sim doctor`: a good fixture download passes; each deliberately broken file is named."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from egophi.sim.cli import main
from egophi.sim.core.errors import InputError
from egophi.sim.datasets.doctor import check_arctic, check_h2o
from egophi.sim.datasets.fixtures.arctic import write_arctic_fixture
from egophi.sim.datasets.fixtures.h2o import write_h2o_fixture
from egophi.sim.datasets.fixtures.mano import write_mano_fixture

F = 24


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    base = tmp_path_factory.mktemp("pristine")
    mano = base / "mano"
    write_mano_fixture(mano / "MANO_RIGHT.pkl", "right")
    write_mano_fixture(mano / "MANO_LEFT.pkl", "left")
    arctic = write_arctic_fixture(base / "arctic", {"s01": ["box_grab_01", "box_use_01"],
                                                    "s05": ["box_use_02"]}, num_frames=F)
    h2o, objects = write_h2o_fixture(base / "h2o", num_frames=F)
    return {"mano": mano, "arctic": arctic, "h2o": h2o, "objects": objects}


@pytest.fixture
def copy(pristine, tmp_path):
    """A private copy of the fixture downloads that a test may break."""
    out = {}
    for key in ("mano", "arctic", "h2o", "objects"):
        out[key] = tmp_path / key
        shutil.copytree(pristine[key], out[key])
    return out


def _paths(report):
    return {p.path for p in report.problems}


def test_good_arctic_download(pristine, capsys):
    report = check_arctic(pristine["arctic"], pristine["mano"], subjects=["s01", "s05"])
    assert report.ok, report.problems
    assert report.counts["sequences"] == 3 and report.counts["sampled"] == 3
    rc = main(["doctor", "--root", str(pristine["arctic"].parent.parent), "--kind", "arctic",
               "--mano-dir", str(pristine["mano"]), "--subjects", "s01", "s05"])
    assert rc == 0 and "all good" in capsys.readouterr().out


def test_arctic_missing_files_are_named(copy, capsys):
    data = copy["arctic"]
    (data / "raw_seqs/s01/box_use_01.egocam.dist.npy").unlink()
    shutil.rmtree(data / "images/s05/box_use_02/0")
    (data / "meta/object_vtemplates/box/parts.json").unlink()
    (copy["mano"] / "MANO_LEFT.pkl").unlink()
    report = check_arctic(data, copy["mano"], subjects=["s01", "s05", "s02"])
    missing = _paths(report)
    for path in ("raw_seqs/s01/box_use_01.egocam.dist.npy", "images/s05/box_use_02/0",
                 "meta/object_vtemplates/box/parts.json", "raw_seqs/s02"):
        assert str(data / path) in missing
    assert str(copy["mano"] / "MANO_LEFT.pkl") in missing
    assert all(p.kind == "missing" for p in report.problems)
    rc = main(["doctor", "--root", str(data), "--kind", "arctic", "--subjects", "s01", "s05"])
    out = capsys.readouterr().out
    assert rc == 1 and "box_use_01.egocam.dist.npy" in out and "3 problem(s)" in out


def test_arctic_bad_shapes_and_missing_images(copy):
    data = copy["arctic"]
    np.save(data / "raw_seqs/s05/box_use_02.object.npy", np.zeros((F, 6)))
    (data / "images/s01/box_grab_01/0/00012.jpg").unlink()
    report = check_arctic(data, subjects=["s01", "s05"])
    bad = [p for p in report.problems if p.kind == "bad"]
    assert len(bad) == 1 and bad[0].path.endswith("box_use_02.object.npy") and "(24, 6)" in bad[0].message
    assert str(data / "images/s01/box_grab_01/0/00012.jpg") in _paths(report)


def test_arctic_missing_meta(copy):
    (copy["arctic"] / "meta/misc.json").unlink()
    report = check_arctic(copy["arctic"], subjects=["s01", "s05"])
    assert str(copy["arctic"] / "meta/misc.json") in _paths(report)


def test_good_and_broken_h2o_download(copy, capsys):
    report = check_h2o(copy["h2o"], copy["mano"], copy["objects"], subjects=[1, 4])
    assert report.ok, report.problems
    cam = copy["h2o"] / "subject4_ego/k1/0/cam4"
    (cam / "obj_pose_rt/000005.txt").unlink()
    (cam / "rgb/000009.png").unlink()
    (copy["h2o"] / "subject1_ego/h1/0/cam4/hand_pose_mano/000003.txt").write_text("1 2 3\n")
    shutil.rmtree(copy["objects"] / "milk")
    report = check_h2o(copy["h2o"], copy["mano"], copy["objects"], subjects=[1, 4], sample=5)
    paths = _paths(report)
    assert str(cam / "obj_pose_rt/000005.txt") in paths
    assert str(cam / "rgb/000009.png") in paths
    assert str(copy["objects"] / "milk/milk.obj") in paths
    bad = [p for p in report.problems if p.kind == "bad"]
    assert any(p.path.endswith("hand_pose_mano/000003.txt") and "3 values" in p.message for p in bad)
    rc = main(["doctor", "--root", str(copy["h2o"]), "--kind", "h2o", "--objects",
               str(copy["objects"]), "--subjects", "1", "4"])
    out = capsys.readouterr().out
    assert rc == 1 and "milk.obj" in out and "000005.txt" in out


def test_bad_arguments_exit_2(tmp_path, capsys):
    rc = main(["doctor", "--root", str(tmp_path / "nope"), "--kind", "arctic"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "nope" in err
    rc = main(["doctor", "--root", str(tmp_path), "--kind", "h2o", "--subjects", "x"])
    assert rc == 2 and "--subjects" in capsys.readouterr().err
    with pytest.raises(InputError):
        check_h2o(tmp_path / "nope")
    with pytest.raises(SystemExit) as e:
        main(["doctor", "--root", str(tmp_path), "--kind", "coco"])
    assert e.value.code == 2
