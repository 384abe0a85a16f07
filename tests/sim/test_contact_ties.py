"""Coincident part faces: which part receives a reaction, and the force's direction, must not
depend on rounding (DESIGN.md, "Coincident surfaces: the tie rule").

The object is the ARCTIC fixture's box: a lid (moving part) resting on its base, the lid's
bottom face coincident with the base's top face at z = 0. Before the tie rule, a 1-ulp change
of the hand vertices moved up to ~200 N here (970 N on the converted fixture) between the
lid's and the base's corners. The rule: of the parts whose nearest distance is within
`TIE_BAND` of the object's nearest distance, the lowest part index gives the normal and the
reaction. These tests try to break it: probes on the seam, at the corners of both parts and
near them, perturbed by 1 ulp and by 1e-9 m, in float32 and float64, on every backend.
"""

from __future__ import annotations

import numpy as np
import pytest

from egophi.sim.formats.sequence import Sequence
from egophi.sim.label.backends import registry
from egophi.sim.physics.contact import ContactParams
from egophi.sim.physics.surface_query import TIE_BAND

K = ContactParams().spring_constant
STEP = 1e-9  # m, the perturbation of the second kind
# A perturbation of dx moves a force by at most k * dx * C (C: see DESIGN.md, "Stability");
# the probes below keep |u| >= 0.5 mm where the normal follows u, so C <= 1 + 0.03 / 5e-4.
C_PROBES = 61.0
ROUND = {np.float64: 1e-4, np.float32: 1e-3}  # N: float32 labels round ~100 N forces
MJX_NOISE = 2e-8  # m, float32 posing and distances of the `mjx` path (DESIGN.md, "Float32")


def box(root):
    from egophi.sim.datasets.fixtures.arctic import write_box_template
    from egophi.sim.objects.load import load_object

    return load_object(str(write_box_template(root / "box"))), root


def probes(obj, n=42, seed=0):
    """Points around the seam z = 0 (inside the base / the lid 0.1-4 mm from it, on it, just
    outside the side faces at its height) and the 16 corners of both parts (nudged outwards)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.045, 0.045, n)
    y = rng.uniform(-0.035, 0.035, n)
    z = rng.choice([-0.004, -0.003, -0.0001, 0.0, 0.0001, 0.003, 0.004], n)
    inner = np.stack([x, y, z], 1)
    side = np.array([[0.0505, 0.01, 0.0], [-0.051, -0.02, 0.0], [0.01, 0.0405, 0.0],
                     [-0.02, -0.0415, 0.0], [0.0505, 0.0, 2e-7], [0.0, -0.0405, -3e-7]])
    corners = obj.verts * (1 + 1e-2)  # 0.5 mm+ outside each corner, both parts
    return np.concatenate([inner, side, corners])


def perturbed(pts, dtype, rng):
    """Frame 0: the probes; then 1-ulp changes (of `dtype`); then +-1e-9 m steps."""
    eps = np.finfo(dtype).eps
    frames = [pts]
    frames += [pts * (1 + rng.integers(-2, 3, pts.shape) * eps) for _ in range(3)]
    frames += [pts + rng.choice([-STEP, STEP], pts.shape) for _ in range(3)]
    return np.stack(frames).astype(dtype)


def hand_topology(n):
    """Faces over n points (a fan: only the vertices matter for the hand labels here)."""
    return np.stack([np.zeros(n - 2, np.int64), np.arange(1, n - 1), np.arange(2, n)], 1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from egophi.sim.scene.build import build_scene
    from egophi.sim.scene.decompose import DecompositionSettings

    obj, root = box(tmp_path_factory.mktemp("ties"))
    pts = probes(obj)
    rng = np.random.default_rng(1)
    left = np.concatenate([perturbed(pts, np.float64, rng), perturbed(pts, np.float32, rng)])
    F = len(left)
    faces = hand_topology(len(pts))
    seq = Sequence(object=str(root / "box"), object_arti=np.zeros(F),
                   object_rot=np.zeros((F, 3)), object_trans=np.zeros((F, 3)),
                   left_verts=left.astype(np.float64), right_verts=left + 1.0,
                   left_faces=faces, right_faces=faces, left_valid=np.ones(F, bool),
                   right_valid=np.ones(F, bool), name="ties")
    scene = build_scene(obj, root / "scene", sequence=seq, cull=False, progress=False,
                        quality_samples=200,
                        decomposition=DecompositionSettings(single_hull_below=10.0))
    return obj, seq, scene


_LABELS: dict = {}


def labels(setup, backend):
    from egophi.sim.label.compute import compute_labels

    if backend not in _LABELS:
        _, seq, scene = setup
        _LABELS[backend] = compute_labels(seq, scene if registry.get(backend).needs_scene else None,
                                          backend=backend, device="cpu", progress=False)
    return _LABELS[backend]


def test_the_probes_reach_the_tie(setup):
    """Inside probes are tied: the lid's bottom and the base's top are equally close."""
    from egophi.sim.physics.reference import reference_query

    obj, _, _ = setup
    pts = probes(obj)[:42]
    lid = obj.face_parts == 1
    d_lid = reference_query(pts, obj.verts, obj.faces[lid]).dist
    d_base = reference_query(pts, obj.verts, obj.faces[~lid]).dist
    seam = (np.abs(pts[:, 2]) <= 0.004) & (np.abs(pts[:, 2]) > 0)
    assert seam.sum() > 20
    np.testing.assert_allclose(np.abs(d_lid[seam]), np.abs(d_base[seam]), atol=1e-12)
    assert TIE_BAND < 1e-5


@pytest.mark.parametrize("backend", registry.names())
def test_forces_and_reactions_survive_ulps_and_nanometres(setup, backend):
    """|delta f| <= k |delta x| C + rounding, on the hand and on the object, for every probe."""
    lab = labels(setup, backend)
    seq = setup[1]
    half = len(lab.left_force) // 2
    for dtype, sl in ((np.float64, slice(0, half)), (np.float32, slice(half, None))):
        x = seq.left_verts[sl]
        dx = np.abs(x[1:] - x[:1]).max(axis=(1, 2))  # (frames,) the largest step, m
        hf, of = lab.left_force[sl].astype(np.float64), lab.object_force[sl].astype(np.float64)
        noise = MJX_NOISE if backend == "mjx" else 0.0
        bound = K * (dx + noise) * C_PROBES + ROUND[dtype]
        assert lab.left_contact[sl][0].sum() > 20
        assert np.all(lab.left_contact[sl] == lab.left_contact[sl][:1])
        jump_h = np.abs(hf[1:] - hf[:1]).max(axis=(1, 2))
        jump_o = np.abs(of[1:] - of[:1]).max(axis=(1, 2))
        assert np.all(jump_h <= bound) and np.all(jump_o <= bound), (dtype.__name__, jump_h,
                                                                       jump_o, bound)


@pytest.mark.parametrize("backend", registry.names())
def test_newton_third_law_per_frame(setup, backend):
    lab = labels(setup, backend)
    total = lab.object_force.astype(np.float64).sum(1) + lab.left_force.astype(np.float64).sum(1)
    assert np.abs(total).max() <= 1e-6 * np.abs(lab.left_force).sum(axis=(1, 2)).max()


def test_every_backend_picks_the_same_part(setup):
    """The tie picks the base (part 0) in float64 and in float32, on every backend: the same
    object vertices receive the reactions, with the same forces within float32 rounding."""
    ref = labels(setup, "reference")
    base = setup[0].parts == 0
    got_lid = np.abs(ref.object_force[0][~base]).sum()
    assert np.abs(ref.object_force[0][base]).sum() > 100.0
    for backend in (b for b in registry.names() if b != "reference"):
        lab = labels(setup, backend)
        np.testing.assert_array_equal(lab.left_contact, ref.left_contact)
        np.testing.assert_allclose(lab.left_force, ref.left_force, atol=1e-3)
        np.testing.assert_allclose(lab.object_force, ref.object_force, atol=1e-3)
    # the lid still receives the reactions of the probes whose nearest part it is alone
    assert got_lid > 0
