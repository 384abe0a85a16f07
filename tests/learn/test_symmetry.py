"""Symmetries of a template and the symmetry-aware pose error MPV-S."""

import numpy as np
import trimesh

from egophi.learn.model.symmetry import axis_rotation, mpv_sym_mm, spin_floor_mm, symmetry_rotations


def _angles(G):
    return np.degrees(np.arccos(np.clip((np.trace(G, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def test_cube_has_its_quarter_turns_and_an_odd_box_has_none():
    cube = trimesh.creation.box((0.08, 0.08, 0.08)).subdivide().vertices
    G = symmetry_rotations(cube, step_deg=5.0)
    assert np.allclose(G[0], np.eye(3))
    zturns = [S for S in G if np.allclose(S @ [0, 0, 1], [0, 0, 1], atol=1e-6)]
    assert sorted(np.round(_angles(np.stack(zturns))).astype(int).tolist()) == [0, 90, 90, 180]
    assert len(G) >= 10  # quarter turns about 3 axes + half-turn compositions (all 24 not claimed)
    odd = trimesh.creation.box((0.10, 0.06, 0.04)).vertices
    odd = np.vstack([odd, [[0.05, 0.03, 0.02 + 0.03]]])  # one corner raised: no symmetry left
    assert len(symmetry_rotations(odd, step_deg=5.0)) == 1


def test_mpv_sym_forgives_a_symmetric_turn_but_not_a_shift():
    cube = trimesh.creation.box((0.08, 0.08, 0.08)).subdivide().vertices + [0.01, 0.0, 0.0]
    G = symmetry_rotations(cube, step_deg=5.0)
    R = axis_rotation([0.3, -0.5, 0.8], 0.7)
    t = np.array([0.02, -0.05, 0.5])
    gt = cube @ R.T + t
    c = cube.mean(0)
    turned = ((cube - c) @ axis_rotation([0, 0, 1], np.pi / 2).T + c) @ R.T + t
    plain = np.linalg.norm(turned - gt, axis=1).mean() * 1000
    sym = mpv_sym_mm(turned[None], R[None], t[None], cube, G)[0]
    assert plain > 40 and sym < 1e-6
    shifted = gt + [0.01, 0.0, 0.0]
    assert np.isclose(mpv_sym_mm(shifted[None], R[None], t[None], cube, G)[0], 10.0, atol=1e-6)


def test_spin_floor_of_a_cylinder_is_the_uniform_spin_average():
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.12, sections=256)
    v = trimesh.sample.sample_surface_even(cyl, 4000, seed=0)[0]
    floor, n = spin_floor_mm(v, step_deg=2.0)
    rho = np.linalg.norm(v[:, :2] - v[:, :2].mean(0), axis=1).mean()
    assert n == 180 and abs(floor - 4 / np.pi * rho * 1000) < 1.0  # E|2 sin(d/2)| = 4/pi
    box = trimesh.creation.box((0.10, 0.06, 0.04)).subdivide().vertices
    floor, n = spin_floor_mm(box, step_deg=2.0, tol_m=1e-4)  # a half-turn about z: 2 turns
    assert n == 2 and floor > 20
    odd = np.vstack([box, [[0.05, 0.03, 0.05]]])
    floor, n = spin_floor_mm(odd, step_deg=2.0, tol_m=1e-4)
    assert n == 1 and floor == 0.0
