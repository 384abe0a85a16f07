"""Synthetic object motions: lift / carry / rotate with a put-down, bounded accelerations."""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.synth.motion import HOLD, MOTIONS, PEAK_ACCEL, PEAK_ANGULAR_ACCEL, object_motion


@pytest.mark.parametrize("motion", MOTIONS)
@pytest.mark.parametrize("frames", [8, 32, 120])
def test_motion_rests_on_the_table_outside_the_hold(motion, frames):
    s = np.linspace(0, 1, frames)
    rot, trans = object_motion(np.random.default_rng(0), motion, s, 30.0, 0.3)
    outside = (s <= HOLD[0]) | (s >= HOLD[1])
    np.testing.assert_allclose(trans[outside & (s <= HOLD[0]), :], 0.0, atol=1e-12)
    np.testing.assert_allclose(trans[outside, 2], 0.0, atol=1e-12)  # on the table before and after
    assert (trans[:, 2] >= -1e-12).all()
    if motion != "static" and frames >= 32:
        assert trans[:, 2].max() > 0.005
    if motion == "rotate" and frames >= 32:
        assert np.ptp(rot[:, 2]) > 0.05


@pytest.mark.parametrize("motion", MOTIONS[1:])
def test_motion_accelerations_are_bounded(motion):
    fps, frames = 30.0, 400  # fine sampling: finite differences ~ the true profile
    s = np.linspace(0, 1, frames)
    rot, trans = object_motion(np.random.default_rng(1), motion, s, fps, 0.0)
    dt = (s[1] - s[0]) * (frames - 1) / fps
    acc = np.diff(trans, 2, axis=0) / dt ** 2
    ang = np.diff(rot[:, 2], 2) / dt ** 2
    assert np.linalg.norm(acc, axis=1).max() <= PEAK_ACCEL * np.sqrt(2) * 1.02
    assert np.abs(ang).max() <= PEAK_ANGULAR_ACCEL * 1.02


def test_generated_sequence_carries_the_hand_with_the_object():
    from egophi.sim.hands.load import load_hand
    from egophi.sim.objects.load import load_object
    from egophi.sim.synth.generate import HandSet, SynthConfig, generate_sequence

    hands = HandSet({side: load_hand("builtin", side) for side in ("left", "right")})
    from egophi.sim.synth.motion import HOLDING_KINDS

    config = SynthConfig(frames=24, iters=60, attempts=2, motions=("carry",), fps=30.0)
    for seed in range(4):  # a plan may fall back to a press, which never lifts the object
        out = generate_sequence(np.random.default_rng(seed), load_object("cube"), hands, config,
                                touch_type="grasp")
        holding = any(t.kind in HOLDING_KINDS for t in out.tracks.values())
        assert out.motion == ("carry" if holding else "static")
        if holding:
            break
    seq = out.sequence
    assert out.motion == "carry" and seq.fps == 30.0
    np.testing.assert_allclose(seq.gravity, (0, 0, -9.81))
    np.testing.assert_allclose(seq.support_plane, (0, 0, 1, 0))
    assert seq.object_trans[:, 2].max() > 0.005
    side = next(iter(out.tracks))
    verts = getattr(seq, f"{side}_verts")
    # while held, the hand moves with the object: its offset from the object is ~constant
    s = np.linspace(0, 1, seq.num_frames)
    held = (s > HOLD[0]) & (s < HOLD[1])
    rel = verts[held].mean(1) - seq.object_trans[held]
    assert np.ptp(rel, axis=0).max() < 0.01
