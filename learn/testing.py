"""Test helpers shipped with egophi.learn: a synthetic dataset, synthetic batches, a stand-in loss.

Nothing in training or prediction imports this module; the tests, `egophi-learn bench` (its
synthetic inputs) and the GPU check scripts do.

`write_synthetic_dataset` writes a tiny dataset in the learning layout (DESIGN.md, "Learning
dataset").
The scene is chosen so that every label can be computed in closed form and obeys the label
definition of DESIGN.md exactly: the objects are spheres (two hemispheres, the upper one the
moving part, hinged about an axis through the centre, so any articulation leaves the shape a
sphere), and the "hands" are small closed icospheres placed around the object. A hand vertex
`p` then has the signed distance `s = |p - c| - r` and the outward normal `(p - c) / |p - c|`;
penalty forces `f = k max(0, delta - s) n` are kept where `s < tau`; each reaction `-f` goes to
the nearest object vertex (a simplification of the barycentric spread that keeps Newton's third
law exact). Images are small non-square JPEGs with the object and hands drawn as discs at their
projected positions, so the K rescaling and the object mask are consistent with the geometry.

Some sequences give their vertices in a world frame with a per-frame `world2cam` (and their
label forces in that world frame, as `egophi-sim label` computes them); others give them in the
camera frame directly, so readers must handle both.

`synthetic_batch` builds a batch in the model's input contract directly (no files), with
plausible geometry and random targets; `simple_losses` is a loss with the contract of
`egophi.learn.model.losses.compute_losses`.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from egophi.sim.core.camera import project
from egophi.sim.core.fileio import atomic_path, save_json, save_npz
from egophi.sim.core.rotation import axis_angle_to_matrix
from egophi.sim.formats.dataset import DatasetInfo, DatasetLayout, write_dataset_info
from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.sequence import SIDES

#: Label parameters used by the fixture (DESIGN.md defaults).
STIFFNESS = 5000.0
ZONE = 0.02
TAU = 0.0025

#: Built fixture objects: name -> (icosphere subdivisions, radius in metres).
FIXTURE_OBJECTS = {"ball": (1, 0.04), "pebble": (2, 0.03)}


def _icosphere(subdivisions: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def write_fixture_object(directory: str | os.PathLike, name: str) -> Path:
    """Write a fixture object template (`mesh.obj`, `parts.json`, `object.json`).

    Args:
      directory: the template directory to create.
      name: a key of `FIXTURE_OBJECTS`.

    Returns:
      The template directory.
    """
    sub, radius = FIXTURE_OBJECTS[name]
    verts, faces = _icosphere(sub, radius)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in verts]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    with atomic_path(directory / "mesh.obj") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    parts = (verts[:, 2] > 0).astype(int).tolist()  # upper hemisphere moves
    save_json(directory / "parts.json", parts, indent=None)
    save_json(directory / "object.json", {
        "units": "m", "mass": 0.1, "axis": [1.0, 0.0, 0.0], "pivot": [0.0, 0.0, 0.0],
        "moving_part": 1, "arti_range": [0.0, 1.0],
    })
    return directory


def _hand_labels(hand: np.ndarray, centre: np.ndarray, radius: float, valid: bool):
    """Closed-form penalty labels of one hand against a sphere; see the module docstring."""
    rel = hand - centre
    norm = np.linalg.norm(rel, axis=-1)
    normal = rel / np.maximum(norm, 1e-12)[:, None]
    signed = norm - radius
    contact = (signed < TAU) & valid
    force = STIFFNESS * np.maximum(0.0, ZONE - signed)[:, None] * normal * contact[:, None]
    dist = np.where(signed < ZONE, signed, np.inf)
    return force, contact, dist


def _draw_disc(pixels: np.ndarray, centre_px, radius_px: float, colour) -> np.ndarray:
    h, w = pixels.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    inside = (xx + 0.5 - centre_px[0]) ** 2 + (yy + 0.5 - centre_px[1]) ** 2 <= radius_px ** 2
    pixels[inside] = colour
    return inside


def _place_hands(rng, trans_cam, radius, hand_verts, valid) -> dict[str, np.ndarray]:
    """(F,V,3) camera-frame hands on either side of the object; their offset from the surface
    varies from penetrating (-8 mm) to clear of the zone (+25 mm). Absent hands are zeros."""
    F = len(trans_cam)
    out = {}
    for side, sign in (("left", -1.0), ("right", 1.0)):
        direction = np.stack([np.full(F, sign), rng.normal(0, 0.3, F), rng.normal(0, 0.3, F)], -1)
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        offset = rng.uniform(-0.008, 0.025, F)
        centres = trans_cam + direction * (radius + 0.02 + offset)[:, None]
        hand_rot = axis_angle_to_matrix(rng.normal(0, 1.0, (F, 3)))
        posed = np.einsum("fij,vj->fvi", hand_rot, hand_verts) + centres[:, None]
        posed[~valid[side]] = 0.0
        out[side] = posed
    return out


def _analytic_labels(hands, valid, trans_cam, radius, obj_posed_cam) -> dict[str, np.ndarray]:
    """The label arrays of one sequence in closed form (see the module docstring)."""
    F, VO = obj_posed_cam.shape[:2]
    labels = {}
    obj_force = np.zeros((F, VO, 3))
    obj_contact = np.zeros((F, VO), bool)
    for side in SIDES:
        verts = hands[side]
        forces, contacts, dists = [], [], []
        for f in range(F):
            force, contact, dist = _hand_labels(verts[f], trans_cam[f], radius, valid[side][f])
            forces.append(force)
            contacts.append(contact)
            dists.append(dist)
            # Reaction on the nearest object vertex; proximity of the object to this hand.
            d2 = ((verts[f][:, None] - obj_posed_cam[f][None]) ** 2).sum(-1)
            nearest = d2.argmin(axis=1)
            np.add.at(obj_force[f], nearest[contact], -force[contact])
            obj_contact[f, nearest[contact]] = True
            if valid[side][f]:
                hand_centre = verts[f].mean(0)
                gap = np.linalg.norm(obj_posed_cam[f] - hand_centre, axis=-1) - 0.02
                obj_contact[f] |= gap < TAU
        labels[key_of(side, "force")] = np.asarray(forces, np.float32)
        labels[key_of(side, "contact")] = np.asarray(contacts, bool)
        labels[key_of(side, "dist")] = np.asarray(dists, np.float32)
    labels[key_of("object", "force")] = obj_force.astype(np.float32)
    labels[key_of("object", "contact")] = obj_contact
    labels["meta"] = np.array(json.dumps({
        "schema": "egophi-labels/1", "units": "N", "k": STIFFNESS, "delta": ZONE, "tau": TAU,
        "backend": "fixture-analytic"}))
    return labels


def _in_world_frame(rng, rot, trans_cam, hands, valid) -> dict[str, np.ndarray]:
    """Sequence arrays in a world frame: cam <- world is a random rigid motion per frame."""
    from scipy.spatial.transform import Rotation

    F = len(rot)
    w2c = np.tile(np.eye(4), (F, 1, 1))
    w2c[:, :3, :3] = axis_angle_to_matrix(rng.normal(0, 0.5, (F, 3)))
    w2c[:, :3, 3] = rng.normal(0, 0.2, (F, 3))
    c2w_r = np.transpose(w2c[:, :3, :3], (0, 2, 1))
    c2w_t = -np.einsum("fij,fj->fi", c2w_r, w2c[:, :3, 3])

    def to_world(x):
        return np.einsum("fij,f...j->f...i", c2w_r, x) + c2w_t.reshape(len(x), *([1] * (x.ndim - 2)), 3)

    rot_world = Rotation.from_matrix(c2w_r @ axis_angle_to_matrix(rot)).as_rotvec()
    return {"object_rot": rot_world, "object_trans": to_world(trans_cam), "world2cam": w2c,
            **{f"{s}_verts": np.where(valid[s][:, None, None], to_world(hands[s]), 0.0)
               for s in SIDES}}


def write_synthetic_dataset(
    root: str | os.PathLike,
    *,
    num_sequences: int = 4,
    num_frames: int = 6,
    image_size: tuple[int, int] = (96, 72),
    seed: int = 0,
    masks: bool = True,
) -> DatasetInfo:
    """Write a small, self-consistent dataset in the learning layout.

    Sequences alternate between the fixture objects (`ball`, `pebble`); even sequences carry a
    `world2cam`, odd ones are already in the camera frame. Splits: all but the last sequence
    are "train", and "val", "test" and "ood" each hold one sequence (the last one for "test"
    and "ood", the first one for "val"), so tests can use any split. The first sequence lists a
    frame subset in `dataset.json` (`frames`), and the last frame of the second sequence has no
    left hand (`left_valid = False`).

    Args:
      root: the dataset directory (created).
      num_sequences: number of sequences (>= 2).
      num_frames: frames per sequence.
      image_size: (W, H) of the stored images, pixels.
      seed: random seed; the same seed writes the same dataset.
      masks: whether to write object masks.

    Returns:
      The written `DatasetInfo`.
    """
    if num_sequences < 2:
        raise ValueError(f"num_sequences must be >= 2, got {num_sequences}")
    rng = np.random.default_rng(seed)
    layout = DatasetLayout(root)
    width, height = image_size
    K = np.array([[1.1 * width, 0.0, width / 2 - 0.5], [0.0, 1.1 * width, height / 2 - 0.5], [0, 0, 1]])
    hand_verts, hand_faces = _icosphere(1, 0.02)
    names = list(FIXTURE_OBJECTS)
    for name in names:
        write_fixture_object(layout.object_dir(name), name)
    seqs = []
    for si in range(num_sequences):
        seq = f"seq{si:02d}"
        seqs.append(seq)
        name = names[si % len(names)]
        sub, radius = FIXTURE_OBJECTS[name]
        obj_verts, _ = _icosphere(sub, radius)
        F = num_frames
        arti = rng.uniform(0.0, 0.5, F)
        rot = rng.normal(0.0, 0.4, (F, 3))
        trans_cam = np.stack([rng.uniform(-0.03, 0.03, F), rng.uniform(-0.02, 0.02, F),
                              rng.uniform(0.35, 0.45, F)], axis=-1)
        valid = {"left": np.ones(F, bool), "right": np.ones(F, bool)}
        if si == 1:
            valid["left"][-1] = False
        hands = _place_hands(rng, trans_cam, radius, hand_verts, valid)
        obj_posed_cam = np.einsum("fij,vj->fvi", axis_angle_to_matrix(rot), obj_verts) + trans_cam[:, None]
        labels = _analytic_labels(hands, valid, trans_cam, radius, obj_posed_cam)
        seq_arrays = {
            "object": np.array(name), "object_arti": arti, "object_rot": rot,
            "object_trans": trans_cam, "left_faces": hand_faces, "right_faces": hand_faces,
            "left_valid": valid["left"], "right_valid": valid["right"],
            "K": K, "image_size": np.array([width, height]),
        }
        if si % 2 == 0:  # labels live in the sequence's frame, as `egophi-sim label` writes them
            seq_arrays.update(_in_world_frame(rng, rot, trans_cam, hands, valid))
            c2w = np.transpose(seq_arrays["world2cam"][:, :3, :3], (0, 2, 1))
            for m in (*SIDES, "object"):
                k = key_of(m, "force")
                labels[k] = np.einsum("fij,fvj->fvi", c2w, labels[k]).astype(np.float32)
        else:
            seq_arrays.update(left_verts=hands["left"], right_verts=hands["right"])
        save_npz(layout.sequence(seq), **seq_arrays)
        save_npz(layout.labels(seq), **labels)

        _write_images(layout, seq, K, (width, height), trans_cam, radius, hands, valid, masks, rng)

    info = DatasetInfo(
        name="fixture", source="synth",
        objects={name: f"objects/{name}" for name in names},
        splits={"train": seqs[:-1], "val": seqs[:1], "test": seqs[-1:], "ood": seqs[-1:]},
        K=K.tolist(), image_size=[width, height], hands="builtin",
        frames={seqs[0]: list(range(0, num_frames, 2))} if num_frames > 2 else {},
        extra={"generator": "egophi.learn.testing", "seed": seed},
    )
    write_dataset_info(root, info)
    return info


def _write_images(layout, seq, K, size, centres, radius, hands, valid, masks, rng):
    from PIL import Image

    def continuous(p):  # pixel-centre convention -> continuous coordinates
        return project(p, K) + 0.5

    width, height = size
    colours = {"left": (40, 200, 60), "right": (40, 60, 200)}
    for f in range(len(centres)):
        pixels = (rng.uniform(60, 120, (height, width, 3))).astype(np.uint8)
        inside = _draw_disc(pixels, continuous(centres[f]), K[0, 0] * radius / centres[f][2], (200, 60, 40))
        for side in SIDES:
            if valid[side][f]:
                c = hands[side][f].mean(0)
                _draw_disc(pixels, continuous(c), K[0, 0] * 0.02 / c[2], colours[side])
        path = layout.image(seq, f)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            Image.fromarray(pixels).save(tmp, format="JPEG", quality=90)
        if masks:
            mpath = layout.mask(seq, f)
            mpath.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(mpath) as tmp:
                Image.fromarray((inside * 255).astype(np.uint8)).save(tmp, format="PNG")


def simple_losses(out: dict, batch: dict, cfg=None):
    """A stand-in for `egophi.learn.model.losses.compute_losses` with the same contract, for tests.

    BCE on contact, contact-weighted L2 on the normalized magnitude, direction L2 inside
    contact, and the final-iteration vertex L1 (in decimetres).

    Returns:
      (total loss, {term name: value}).
    """
    import torch
    import torch.nn.functional as F

    from egophi.learn.data.dataset import MESHES

    terms = {}
    for m in MESHES:
        gt = batch[key_of(m, "contact")]
        terms[key_of(m, "contact")] = F.binary_cross_entropy_with_logits(out[m]["contact_logit"].float(), gt)
        weight = 1.0 + 10.0 * gt
        terms[f"{m}_mag"] = (weight * (out[m]["force_mag"].float() - batch[f"{m}_force_mag"]) ** 2).mean()
        terms[f"{m}_dir"] = ((out[m]["force_dir"].float() - batch[f"{m}_force_dir"]) ** 2).sum(-1).mul(gt).mean()
    terms["verts"] = (out["pose"][-1]["verts"].float() - batch["obj_verts"]).abs().mean() * 10.0
    total = torch.stack(list(terms.values())).sum()
    return total, {k: v.detach() for k, v in terms.items()}


# ---------------------------------------------------------------------------------------------
# Synthetic batches (no files)


def sphere_points(n: int, radii, seed: int = 0):
    """`(n, 3)` Fibonacci-sphere points scaled per axis by `radii` (m): a mesh-like surface."""
    import torch

    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    p = torch.stack([torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi),
                     torch.cos(phi)], dim=-1)
    g = torch.Generator().manual_seed(seed)
    p = p + 0.01 * torch.randn(p.shape, generator=g, dtype=torch.float64)
    return (p * torch.tensor(radii, dtype=torch.float64)).float()


def knn_edges(points, k: int = 6):
    """`(2, V k)` int64 edges of each point to its `k` nearest neighbours (mesh-like degree)."""
    import torch

    d = torch.cdist(points, points)
    d.fill_diagonal_(float("inf"))
    nbr = d.topk(k, largest=False).indices
    src = torch.arange(len(points))[:, None].expand(-1, k)
    return torch.stack([src.reshape(-1), nbr.reshape(-1)])


def synthetic_batch(batch_size: int, object_verts: int = 1000, hand_verts: int = 778,
                    device="cpu", seed: int = 0, targets: bool = True) -> dict:
    """A batch in the `egophi.learn` contract with plausible geometry (and random targets).

    Hands are flattened ellipsoids 8 cm left/right of a point 45 cm in front of the camera;
    the object is a 7 x 5 x 4 cm ellipsoid between them in a random pose.
    """
    import torch

    from egophi.learn.data.dataset import to_device
    from egophi.learn.model.rotation6d import rotation_6d_to_matrix

    g = torch.Generator().manual_seed(seed)
    b = batch_size
    f = 180.0
    K = torch.tensor([[f, 0.0, 111.5], [0.0, f, 111.5], [0.0, 0.0, 1.0]]).expand(b, 3, 3)
    hand = sphere_points(hand_verts, (0.045, 0.02, 0.09), seed)
    centre = torch.tensor([0.0, 0.03, 0.45])
    jitter = 0.01 * torch.randn(b, 2, 3, generator=g)
    left = hand[None] + centre + torch.tensor([-0.08, 0.0, 0.0]) + jitter[:, 0, None]
    right = hand[None] + centre + torch.tensor([0.08, 0.0, 0.0]) + jitter[:, 1, None]
    template = sphere_points(object_verts, (0.07, 0.05, 0.04), seed + 1)
    R = rotation_6d_to_matrix(torch.randn(b, 6, generator=g))
    t = centre + 0.02 * torch.randn(b, 3, generator=g)
    obj = template[None] @ R.transpose(1, 2) + t[:, None]
    uv = obj[..., :2] / obj[..., 2:] * f + 111.5
    box = torch.cat([uv.amin(1) + 0.5, uv.amax(1) + 0.5], dim=-1).clamp(0, 224)
    batch = {
        "image": torch.randn(b, 3, 224, 224, generator=g), "K": K.clone(), "box": box,
        "left_verts": left, "right_verts": right,
        "left_valid": torch.ones(b, dtype=torch.bool),
        "right_valid": torch.ones(b, dtype=torch.bool),
        "obj_template": template[None].expand(b, -1, -1).clone(),
        "edges": {"left": knn_edges(hand), "right": knn_edges(hand),
                  "object": knn_edges(template)},
    }
    if targets:
        batch.update({"obj_rot": R, "obj_trans": t, "obj_verts": obj})
        for m, v in (("left", hand_verts), ("right", hand_verts), ("object", object_verts)):
            contact = (torch.rand(b, v, generator=g) < 0.08).float()
            direction = torch.randn(b, v, 3, generator=g)
            direction = direction / direction.norm(dim=-1, keepdim=True) * contact[..., None]
            mag = torch.rand(b, v, generator=g) * contact
            batch.update({key_of(m, "contact"): contact, f"{m}_force_mag": mag,
                          f"{m}_force_dir": direction, key_of(m, "force"): mag[..., None] * direction})
    return to_device(batch, device)
