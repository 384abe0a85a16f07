"""Bad options and Ctrl-C of egophi-learn (docs/DESIGN.md "Bad input and faults")."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from egophi.learn import cli
from egophi.learn.testing import write_synthetic_dataset


def _learn(capsys, *argv):
    rc = cli.main(list(map(str, argv)))
    return rc, capsys.readouterr().err


def test_bad_options_leave_nothing(tmp_path, capsys):
    f = tmp_path / "FILE"
    f.write_text("keep me")
    cases = [
        (("fit", "--data", tmp_path / "x", "--out", tmp_path / "run", "--lr", "-1"), "--lr"),
        (("fit", "--data", tmp_path / "x", "--out", f), "this is a file"),
        (("predict", "--checkpoint", "c.pt", "--out", tmp_path / "p", "--batch", "-3"), "--batch"),
        (("predict", "--checkpoint", "c.pt", "--out", f), "this is a file"),
        (("evaluate", "--data", tmp_path / "x", "--out", f), "not written by this command"),
    ]
    for argv, words in cases:
        rc, err = _learn(capsys, *argv)
        assert rc == 2 and words in err and err.count("\n") == 1 and "Traceback" not in err
    assert f.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]  # no RUN/config.json


def test_ctrl_c_on_fit_says_which_step_is_saved(tmp_path):
    data = tmp_path / "data"
    write_synthetic_dataset(data, num_sequences=2, num_frames=4)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "egophi.learn.cli", "fit", "--data", str(data), "--out",
           str(run), "--config", "tiny", "--batch", "2", "--epochs", "100000", "--val-every",
           "2", "--device", "cpu", "--threads", "1"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while not (run / "checkpoint.pt").is_file() and time.time() < deadline and p.poll() is None:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "fit: step 1/" in err  # a progress line although stderr is not a terminal
    last = err.strip().splitlines()[-1]
    assert last.startswith("egophi-learn: interrupted: fit stopped after step")
    assert "checkpoint.pt holds step" in last and "--resume" in last
    assert "pure virtual" not in err and "Traceback" not in err
