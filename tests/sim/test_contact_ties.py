"""Coincident surfaces: which part receives a reaction must not depend on rounding.

Two boxes stacked with a shared face (a lid on a base, as in the ARCTIC fixture's box). A hand
vertex inside, near the shared plane, is exactly as close to the base's top face as to the
lid's bottom face, so the reference query's choice between them, and with it which part's
vertices receive the reaction, follows the last bits of the input. Known defect, found on
2026-12-24 when a new CPU class changed the converted ARCTIC fixture's object forces by up to
~970 N at one corner: strict xfail until a tie rule (split between, or a fixed order among,
faces at equal distance) lands in every backend.
"""

from __future__ import annotations

import numpy as np
import pytest


def stacked_boxes():
    import trimesh

    base = trimesh.creation.box((0.1, 0.1, 0.1))
    base.apply_translation((0, 0, 0.05))
    lid = trimesh.creation.box((0.1, 0.1, 0.1))
    lid.apply_translation((0, 0, 0.15))
    return (np.concatenate([base.vertices, lid.vertices]),
            np.concatenate([base.faces, lid.faces + len(base.vertices)]))


def receivers(points, verts, faces) -> frozenset:
    from egophi.sim.physics.contact import spread_reaction
    from egophi.sim.physics.reference import reference_query

    q = reference_query(points, verts, faces, max_dist=0.02)
    force = -np.ones((len(points), 3))
    r = spread_reaction(force[None], q.face[None], q.bary[None], faces, len(verts))[0]
    return frozenset(np.flatnonzero(np.abs(r).sum(1) > 0).tolist())


def test_the_probe_reaches_the_tie():
    """The two points are inside, 4 and 3 mm from the shared plane (the probe below is real)."""
    from egophi.sim.physics.reference import reference_query

    verts, faces = stacked_boxes()
    q = reference_query(np.array([[0.012, -0.017, 0.096], [0.021, 0.013, 0.103]]), verts, faces,
                        max_dist=0.02)
    np.testing.assert_allclose(q.dist, [-0.004, -0.003], atol=1e-12)


@pytest.mark.xfail(strict=True, reason="known defect: ties between coincident faces follow rounding")
def test_reaction_recipients_survive_one_ulp():
    verts, faces = stacked_boxes()
    p0 = np.array([[0.012, -0.017, 0.096], [0.021, 0.013, 0.103]])
    rng = np.random.default_rng(0)
    seen = {receivers(p0 * (1 + rng.integers(-2, 3, p0.shape) * 2.0**-52), verts, faces)
            for _ in range(40)}
    assert len(seen) == 1, f"1-ulp changes give {len(seen)} different receiving vertex sets"
