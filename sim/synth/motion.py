"""Object motions of synthetic sequences: lift, carry and rotate, each ending in a put-down.

Synthetic sequences live in the world frame of `egophi.sim.synth.generate` (table top z = 0, +z up,
gravity (0, 0, -9.81) m/s^2) at `SynthConfig.fps` frames per second. While the hands hold the
object (normalized time `HOLD = (0.26, 0.78)`, inside every hand's touch..release interval), a
moving sequence

* lifts the object off the table (first 30 % of the hold),
* then holds it up (`lift`), moves it horizontally (`carry`) or turns it about the vertical
  axis (`rotate`),
* and puts it down on the table again (last 30 %), where it rests until the hands have left.

Every profile is a minimum-jerk polynomial (continuous acceleration, zero velocity and
acceleration at both ends) whose size is capped so that the peak linear acceleration along each axis stays below
`PEAK_ACCEL` and the peak angular acceleration below `PEAK_ANGULAR_ACCEL` at the sequence's
frame rate (short sequences move less). `static` keeps the object on the table. Only grasp kinds
that can hold an object off a table (`HOLDING_KINDS`) get a moving motion.
"""

from __future__ import annotations

import numpy as np

MOTIONS = ("static", "lift", "carry", "rotate")
HOLDING_KINDS = ("pinch", "multi", "grasp")
HOLD = (0.26, 0.78)
PEAK_ACCEL = 3.0  # m/s^2
PEAK_ANGULAR_ACCEL = 10.0  # rad/s^2
_MJ_PEAK = 10 / np.sqrt(3)  # peak of d2/dx2 of the minimum-jerk step 10x^3 - 15x^4 + 6x^5
GRAVITY = (0.0, 0.0, -9.81)  # m/s^2, synth world frame
TABLE_PLANE = (0.0, 0.0, 1.0, 0.0)  # n.x + d = 0: the table top, normal up towards the object


def min_jerk(x: np.ndarray) -> np.ndarray:
    """The minimum-jerk step 0 -> 1 on [0, 1] (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return x ** 3 * (10 - 15 * x + 6 * x * x)


def _capped(want: float, duration: float, peak: float) -> float:
    """The largest step no longer than `want` whose min-jerk profile over `duration` s peaks
    at `peak` (m/s^2 or rad/s^2)."""
    return float(min(want, peak * duration * duration / _MJ_PEAK))


def choose_motion(rng: np.random.Generator, motions: tuple[str, ...], kinds: dict[str, str]) -> str:
    """A motion from `motions` for hands of these grasp kinds (`static` if none can hold)."""
    if not any(k in HOLDING_KINDS for k in kinds.values()):
        return "static"
    return str(rng.choice(list(motions))) if len(motions) > 1 else motions[0]


def object_motion(rng: np.random.Generator, motion: str, s: np.ndarray, fps: float,
                  yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Object rotation (F,3 axis-angle) and translation (F,3) of one motion.

    Args:
      rng: random generator (used only for moving motions).
      motion: one of MOTIONS.
      s: (F,) normalized time in [0, 1].
      fps: frame rate, Hz (sets the durations in seconds).
      yaw: the object's resting yaw, rad.
    """
    F = len(s)
    rot = np.tile([0.0, 0.0, yaw], (F, 1))
    trans = np.zeros((F, 3))
    if motion == "static" or F < 2:
        return rot, trans
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r} (choose from {MOTIONS})")
    t0, t1 = HOLD
    seconds = (t1 - t0) * (F - 1) / fps
    a, b = t0 + 0.3 * (t1 - t0), t1 - 0.3 * (t1 - t0)
    height = _capped(rng.uniform(0.04, 0.10), 0.3 * seconds, PEAK_ACCEL)
    trans[:, 2] = height * (min_jerk((s - t0) / (a - t0)) - min_jerk((s - b) / (t1 - b)))
    if motion == "carry":
        heading = rng.uniform(-np.pi, np.pi)
        dist = _capped(rng.uniform(0.08, 0.25), seconds, PEAK_ACCEL)
        trans[:, :2] = dist * min_jerk((s - t0) / (t1 - t0))[:, None] * [np.cos(heading),
                                                                           np.sin(heading)]
    elif motion == "rotate":
        turn = _capped(rng.uniform(0.5, 1.5), 0.4 * seconds, PEAK_ANGULAR_ACCEL)
        rot[:, 2] += rng.choice([-1.0, 1.0]) * turn * min_jerk((s - a) / (b - a))
    return rot, trans
