"""Equilibrium labels against closed-form answers and the float64 cvxpy/Clarabel reference."""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.equilibrium.balance import BalanceConfig, balance_labels
from egophi.sim.objects.load import load_template
from tests.sim.balance_cases import FPS, HALF, MASS, G, object_forces, scenario, write_box

REL = 1e-4


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    return load_template(write_box(tmp_path_factory.mktemp("box") / "box"), name="box")


@pytest.fixture(autouse=True, scope="module")
def x64():
    import jax

    with jax.enable_x64(True):
        yield


def _balance(seq, lab, box, **kw):
    return balance_labels(seq, lab, box, BalanceConfig(**kw))


def _split(out, side, normal):
    f = object_forces(out, side)
    fn = f @ normal
    return f, fn[..., None] * normal, f - fn[..., None] * normal


def _close(a, b, scale):
    np.testing.assert_allclose(a, b, rtol=0, atol=REL * scale)


def test_pinch_lifted_at_constant_velocity(box):
    seq, lab = scenario(("+x", "-x"), velocity=(0.0, 0.0, 0.2))
    out = _balance(seq, lab, box)
    assert out.extra["eq_feasible"].all() and (out.extra["eq_status"] == 0).all()
    _, nl, tl = _split(out, "left", np.array([-1.0, 0, 0]))
    _, nr, tr = _split(out, "right", np.array([1.0, 0, 0]))
    mg = MASS * G
    _close((tl.sum(1) + tr.sum(1)), np.tile([0, 0, mg], (seq.num_frames, 1)), mg)  # tangential = m g
    _close(nl.sum(1) + nr.sum(1), np.zeros((seq.num_frames, 3)), mg)  # normals cancel
    assert np.abs(out.extra["eq_residual"]).max() < REL * mg
    # the hand-side arrays: normal / tangent magnitudes agree with the vectors
    _close(out.extra["left_force_eq_tangent"].sum(1), np.full(seq.num_frames, mg / 2), mg)


def test_box_on_a_flat_palm(box):
    seq, lab = scenario(("-z", ""), velocity=(0.05, 0.0, 0.0))
    out = _balance(seq, lab, box)
    f, n, t = _split(out, "left", np.array([0, 0, 1.0]))
    mg = MASS * G
    _close(n.sum(1)[:, 2], np.full(seq.num_frames, mg), mg)
    assert np.abs(t).max() < REL * mg
    assert out.extra["eq_feasible"].all()


@pytest.mark.parametrize("faces", [("+x", "-x"), ("-z", "")])
def test_accelerating_at_2_m_s2(box, faces):
    seq, lab = scenario(faces, accel=(0.0, 0.0, 2.0), velocity=(0.0, 0.0, 0.0))
    out = _balance(seq, lab, box)
    need = MASS * (G + 2.0)
    total = sum(object_forces(out, s).sum(1) for s in ("left", "right"))
    _close(total, np.tile([0, 0, need], (seq.num_frames, 1)), need)
    np.testing.assert_allclose(out.extra["eq_wrench"][:, 2], need, rtol=1e-9)
    assert out.extra["eq_feasible"].all()


def test_spin_about_vertical_axis_torque_balance(box):
    alpha = 6.0
    seq, lab = scenario(("-z", ""), spin_accel=alpha, velocity=(0, 0, 0))
    out = _balance(seq, lab, box)
    Izz = MASS * ((2 * HALF[0]) ** 2 + (2 * HALF[1]) ** 2) / 12
    w = alpha * np.arange(seq.num_frames) / FPS  # about a principal axis: w x I w = 0
    _close(out.extra["eq_wrench"][:, 5], np.full(seq.num_frames, Izz * alpha), Izz * alpha)
    _close(out.extra["eq_wrench"][:, 3:5], np.zeros((seq.num_frames, 2)), Izz * alpha)
    f = object_forces(out, "left")
    r = seq.left_verts - out.extra["eq_com"][:, None]
    torque = np.cross(r, f).sum(1)
    _close(torque, out.extra["eq_wrench"][:, 3:], Izz * alpha)
    assert out.extra["eq_feasible"].all() and np.isfinite(w).all()


def test_pinch_needing_more_than_mu_is_flagged(box):
    seq, lab = scenario(("+x", "-x"), tilt=0.7, velocity=(0, 0, 0))  # tan 0.7 = 0.84 > 0.5
    out = _balance(seq, lab, box, mu=0.5)
    assert not out.extra["eq_feasible"].any() and (out.extra["eq_status"] == 2).all()
    mg = MASS * G
    want = np.tile([0, 0, mg, 0, 0, 0], (seq.num_frames, 1))  # nothing can push the box up
    _close(out.extra["eq_residual"], want, mg)
    ok = _balance(seq, lab, box, mu=1.0)  # tan 0.7 < 1: squeezing harder lifts it
    assert ok.extra["eq_feasible"].all()


def test_frames_without_contact_or_motion_are_flagged_not_dropped(box):
    frames = np.ones(9, bool)
    frames[5:8] = False
    seq, lab = scenario(("+x", "-x"), contact_frames=frames)
    out = _balance(seq, lab, box)
    assert (out.extra["eq_status"][5:8] == 1).all() and out.extra["eq_feasible"][frames].all()
    _close(out.extra["eq_residual"][5:8], out.extra["eq_wrench"][5:8], MASS * G)
    seq2 = seq.replace(object_valid=np.r_[np.zeros(3, bool), np.ones(6, bool)])
    out2 = _balance(seq2, lab, box)
    assert (out2.extra["eq_status"][:3] == 3).all() and np.isnan(out2.extra["eq_residual"][:3]).all()
    assert (out2.extra["eq_status"][3:] != 3).all()


@pytest.mark.parametrize("case", ["pinch", "palm", "spin", "wedge"])
def test_matches_cpu_reference(box, case):
    pytest.importorskip("cvxpy")
    from egophi.sim.equilibrium.balance import gather_contacts
    from egophi.sim.equilibrium.dynamics import sequence_dynamics
    from egophi.sim.equilibrium.reference import solve_frame_reference

    kw = {"pinch": dict(faces=("+x", "-x")), "palm": dict(faces=("-z", "")),
          "spin": dict(faces=("-z", "+x"), spin_accel=5.0), "wedge": dict(faces=("+x", "-x"), tilt=0.7)}[case]
    seq, lab = scenario(**kw)
    out = _balance(seq, lab, box)
    dyn = sequence_dynamics(seq, box, FPS, (0, 0, -G))
    contacts, _ = gather_contacts(seq, lab)
    for f in (0, 4, 8):
        m = contacts.mask[f]
        ref = solve_frame_reference(contacts.points[f, m] - dyn.com[f], contacts.normals[f, m],
                                    contacts.penalty[f, m], dyn.wrench[f], 0.5)
        got = np.concatenate([object_forces(out, s)[f][lab.hand(s)[1][f]] for s in ("left", "right")])
        scale = np.abs(ref["forces"]).max() + 1e-12
        np.testing.assert_allclose(got, ref["forces"], rtol=0, atol=REL * max(scale, MASS * G))
        assert ref["feasible"] == bool(out.extra["eq_feasible"][f])
        _close(out.extra["eq_residual"][f], ref["residual"], MASS * G)


def _jax_pipeline(box, seq, lab):
    """loss(trans, rot, mu): a fixed weighting of the equilibrium forces, all in JAX."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.equilibrium.balance import gather_contacts
    from egophi.sim.equilibrium.dynamics import (
        object_inertia,
        part_transforms_jax,
        savgol,
        wrench_from_transforms,
    )
    from egophi.sim.equilibrium.solver import solve

    inertia, sg = object_inertia(box), savgol(seq.num_frames, FPS)
    contacts, _ = gather_contacts(seq, lab)
    weights = np.random.default_rng(0).normal(size=contacts.points.shape)

    def loss(trans, rot, mu):
        tf = part_transforms_jax(box, jnp.zeros(seq.num_frames), rot, trans)
        dyn = wrench_from_transforms(tf, inertia, sg, jnp.array([0, 0, -G]), xp=jnp)
        out = solve(contacts.points - dyn["com"][:, None], contacts.normals, contacts.penalty,
                    contacts.mask, dyn["wrench"], mu)
        return jnp.sum(out["forces"] * weights)
    return jax.jit(loss)


def test_grad_through_the_solve_matches_finite_differences(box):
    import jax

    seq, lab = scenario(("+x", "-z"), accel=(0.5, 0.0, 1.0), spin_accel=2.0)
    loss = _jax_pipeline(box, seq, lab)
    trans, rot, mu = np.asarray(seq.object_trans), np.asarray(seq.object_rot), 0.5
    g_trans, g_rot, g_mu = jax.grad(loss, argnums=(0, 1, 2))(trans, rot, mu)
    eps = 1e-6
    for arr, grad, idx in ((trans, g_trans, (4, 2)), (trans, g_trans, (3, 0)), (rot, g_rot, (4, 2)),
                           (rot, g_rot, (2, 0))):
        which = 0 if arr is trans else 1
        plus, minus = [a.copy() for a in (arr, arr)]
        plus[idx] += eps
        minus[idx] -= eps
        args_p = (plus, rot) if which == 0 else (trans, plus)
        args_m = (minus, rot) if which == 0 else (trans, minus)
        fd = (loss(*args_p, mu) - loss(*args_m, mu)) / (2 * eps)
        assert abs(float(grad[idx]) - float(fd)) <= 1e-3 * max(abs(float(fd)), 1e-2), (idx, grad[idx], fd)
    fd_mu = (loss(trans, rot, mu + eps) - loss(trans, rot, mu - eps)) / (2 * eps)
    assert abs(float(g_mu) - float(fd_mu)) <= 1e-3 * max(abs(float(fd_mu)), 1e-2)


def test_grad_wrt_mu_of_a_minimal_grip_pinch(box):
    """Closed form: each pad's normal force is (m g / 2) / mu at the minimal grip."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.equilibrium.balance import gather_contacts
    from egophi.sim.equilibrium.dynamics import sequence_dynamics
    from egophi.sim.equilibrium.solver import solve

    seq, lab = scenario(("+x", "-x"))
    dyn = sequence_dynamics(seq, box, FPS, (0, 0, -G))
    c, _ = gather_contacts(seq, lab)

    def normal_left(mu):
        out = solve(c.points - dyn.com[:, None], c.normals, c.penalty, c.mask, dyn.wrench, mu)
        return jnp.sum(out["forces"][4, :9] @ jnp.array([-1.0, 0, 0]))
    normal_left = jax.jit(normal_left)
    mu = 0.5
    np.testing.assert_allclose(float(normal_left(mu)), MASS * G / 2 / mu, rtol=REL)
    np.testing.assert_allclose(float(jax.grad(normal_left)(mu)), -MASS * G / 2 / mu ** 2, rtol=1e-3)
