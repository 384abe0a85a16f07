"""The one sequence driver (`label.driver.drive`) with a fake executor: batches, overflow
reruns, fallback frames, invalid frames and meta, without JAX or a scene."""

from __future__ import annotations

import numpy as np

from egophi.sim.label.driver import Executor, drive

V, VO = 3, 4  # hand and object vertices


class FakeExecutor(Executor):
    """Frame f gets force f on every vertex; frames in `needs` need a zone of that size;
    frames in `flag` are not certified (the fallback gives them force -1)."""

    def __init__(self, num_frames, batch, needs=None, flag=(), zone=(1, 1)):
        self.num_frames, self.batch, self.zone = num_frames, batch, zone
        self.nv = {"left": V, "right": V}
        self.valid = {"left": np.arange(num_frames) != 2, "right": np.ones(num_frames, bool)}
        self.num_object_verts = VO
        self.needs, self.flag = needs or {}, set(flag)
        self.calls, self.finished = [], None

    def dispatch(self, lo, hi, zone):
        self.calls.append((lo, hi, zone))
        B = self.batch  # padded to the batch, as the jitted executors do
        f = np.minimum(np.arange(lo, lo + B), self.num_frames - 1)
        need = np.array([self.needs.get(int(i), 1) for i in f])
        out = {f"{s}_{k}": v for s in ("left", "right") for k, v in (
            ("force", np.broadcast_to(f[:, None, None], (B, V, 3)).astype(np.float32)),
            ("contact", np.ones((B, V), bool)), ("dist", np.zeros((B, V), np.float32)))}
        out.update(object_force=np.zeros((B, VO, 3), np.float32),
                   object_contact=np.zeros((B, VO), bool), overflow=need > zone[0],
                   num_zone=need, fallback=np.isin(f, list(self.flag)),
                   ambiguous=np.ones(B, np.int64))
        return out

    def grow(self, zone, res, n):
        return (int(np.max(res["num_zone"][:n])), zone[1])

    def finish(self, zone):
        self.finished = zone

    def fallback(self, frames):
        n = len(frames)
        return {**{f"{s}_{k}": v for s in ("left", "right") for k, v in (
            ("force", np.full((n, V, 3), -1, np.float32)), ("contact", np.zeros((n, V), bool)),
            ("dist", np.full((n, V), 0.5, np.float32)))},
            "object_force": np.zeros((n, VO, 3), np.float32),
            "object_contact": np.zeros((n, VO), bool), "ambiguous": np.zeros(n, np.int64)}


def test_batches_overflow_fallback_and_invalid_frames():
    ex = FakeExecutor(7, batch=3, needs={4: 5}, flag=(1, 6))
    out, meta = drive(ex, progress=False)
    # frames 0-2, 3-5, 6 (padded to 3; in flight while 3-5 is fetched), then 3-5 again: frame
    # 4 overflowed, rerun with the grown zone
    assert ex.calls == [(0, 3, (1, 1)), (3, 6, (1, 1)), (6, 7, (1, 1)), (3, 6, (5, 1))]
    assert ex.finished == (5, 1)
    force = out["right_force"][:, 0, 0]
    np.testing.assert_array_equal(force, [0, -1, 2, 3, 4, 5, -1])  # flagged: the fallback's
    assert not out["left_contact"][2].any() and np.isinf(out["left_dist"][2]).all()  # invalid
    assert (out["left_force"][2] == 0).all() and out["right_contact"][2].all()
    assert meta["fallback_frames"] == 2 and meta["zone_reruns"] == 1
    assert meta["max_zone"] == 5 and meta["max_obj"] == 1 and meta["max_zone_vertices"] == 5
    assert meta["sign_ambiguous"] == 5  # the fallback's counts replace the flagged frames'
    assert set(meta["timing"]) == {"first_call_s", "frames_per_s_after_compile"}


def test_idle_executor_labels_nothing():
    ex = FakeExecutor(4, batch=2)
    ex.idle = True
    out, meta = drive(ex, progress=False)
    assert ex.calls == [] and not out["left_contact"].any() and np.isinf(out["right_dist"]).all()
    assert "fallback_frames" not in meta and meta["zone_reruns"] == 0
