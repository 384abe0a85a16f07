"""A tiny synthetic dataset in the learning layout (DESIGN.md, "Learning dataset"), for tests.

The scene is chosen so that every label can be computed in closed form and obeys the label
definition of DESIGN.md exactly: the objects are spheres (two hemispheres, the upper one the
moving part, hinged about an axis through the centre, so any articulation leaves the shape a
sphere), and the "hands" are small closed icospheres placed around the object. A hand vertex
`p` then has the signed distance `s = |p - c| - r` and the outward normal `(p - c) / |p - c|`;
penalty forces `f = k max(0, delta - s) n` are kept where `s < tau`; each reaction `-f` goes to
the nearest object vertex (a simplification of the barycentric spread that keeps Newton's third
law exact). Images are small non-square JPEGs with the object and hands drawn as discs at their
projected positions, so the K rescaling and the object mask are consistent with the geometry.

Some sequences give their vertices in a world frame with a per-frame `world2cam`; others give
them in the camera frame directly, so readers must handle both.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from egophi.sim.dataset import DatasetInfo, DatasetLayout, write_dataset_info
from egophi.sim.fileio import atomic_path, save_json, save_npz
from egophi.sim.rotation import axis_angle_to_matrix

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
        # The hands sit on either side of the object; their offset from the surface varies
        # from penetrating (-8 mm) to clear of the zone (+25 mm).
        left_cam, right_cam = [], []
        valid = {"left": np.ones(F, bool), "right": np.ones(F, bool)}
        if si == 1:
            valid["left"][-1] = False
        for side, sign, store in (("left", -1.0, left_cam), ("right", 1.0, right_cam)):
            direction = np.stack([np.full(F, sign), rng.normal(0, 0.3, F), rng.normal(0, 0.3, F)], -1)
            direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
            offset = rng.uniform(-0.008, 0.025, F)
            centres = trans_cam + direction * (radius + 0.02 + offset)[:, None]
            hand_rot = axis_angle_to_matrix(rng.normal(0, 1.0, (F, 3)))
            posed = np.einsum("fij,vj->fvi", hand_rot, hand_verts) + centres[:, None]
            posed[~valid[side]] = 0.0
            store.append(posed)
        left_cam, right_cam = left_cam[0], right_cam[0]

        labels = {}
        obj_posed_cam = np.einsum("fij,vj->fvi", axis_angle_to_matrix(rot), obj_verts) + trans_cam[:, None]
        obj_force = np.zeros((F, len(obj_verts), 3))
        obj_contact = np.zeros((F, len(obj_verts)), bool)
        for side, verts in (("left", left_cam), ("right", right_cam)):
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
            labels[f"{side}_force"] = np.asarray(forces, np.float32)
            labels[f"{side}_contact"] = np.asarray(contacts, bool)
            labels[f"{side}_dist"] = np.asarray(dists, np.float32)
        labels["object_force"] = obj_force.astype(np.float32)
        labels["object_contact"] = obj_contact
        labels["meta"] = np.array(json.dumps({
            "schema": "egophi-labels/1", "units": "N", "k": STIFFNESS, "delta": ZONE, "tau": TAU,
            "backend": "fixture-analytic"}))

        seq_arrays = {
            "object": np.array(name), "object_arti": arti, "object_rot": rot,
            "object_trans": trans_cam, "left_faces": hand_faces, "right_faces": hand_faces,
            "left_valid": valid["left"], "right_valid": valid["right"],
            "K": K, "image_size": np.array([width, height]),
        }
        if si % 2 == 0:
            # World frame: cam <- world is a random rigid motion; store world coordinates.
            w2c = np.tile(np.eye(4), (F, 1, 1))
            w2c[:, :3, :3] = axis_angle_to_matrix(rng.normal(0, 0.5, (F, 3)))
            w2c[:, :3, 3] = rng.normal(0, 0.2, (F, 3))
            c2w_r = np.transpose(w2c[:, :3, :3], (0, 2, 1))
            c2w_t = -np.einsum("fij,fj->fi", c2w_r, w2c[:, :3, 3])

            def to_world(x, c2w_r=c2w_r, c2w_t=c2w_t):
                return np.einsum("fij,f...j->f...i", c2w_r, x) + c2w_t.reshape(len(x), *([1] * (x.ndim - 2)), 3)

            from scipy.spatial.transform import Rotation

            rot_world = Rotation.from_matrix(c2w_r @ axis_angle_to_matrix(rot)).as_rotvec()
            seq_arrays.update(
                object_rot=rot_world, object_trans=to_world(trans_cam),
                left_verts=np.where(valid["left"][:, None, None], to_world(left_cam), 0.0),
                right_verts=np.where(valid["right"][:, None, None], to_world(right_cam), 0.0),
                world2cam=w2c)
        else:
            seq_arrays.update(left_verts=left_cam, right_verts=right_cam)
        save_npz(layout.sequence(seq), **seq_arrays)
        save_npz(layout.labels(seq), **labels)

        _write_images(layout, seq, K, (width, height), trans_cam, radius, left_cam, right_cam,
                      valid, masks, rng)

    info = DatasetInfo(
        name="fixture", source="synth",
        objects={name: f"objects/{name}" for name in names},
        splits={"train": seqs[:-1], "val": seqs[:1], "test": seqs[-1:], "ood": seqs[-1:]},
        K=K.tolist(), image_size=[width, height], hands="builtin",
        frames={seqs[0]: list(range(0, num_frames, 2))} if num_frames > 2 else {},
        extra={"generator": "egophi.learn.fixtures", "seed": seed},
    )
    write_dataset_info(root, info)
    return info


def _write_images(layout, seq, K, size, centres, radius, left, right, valid, masks, rng):
    from PIL import Image

    width, height = size
    for f in range(len(centres)):
        pixels = (rng.uniform(60, 120, (height, width, 3))).astype(np.uint8)
        def project(p):
            uvw = K @ p
            return uvw[:2] / uvw[2] + 0.5  # pixel-centre convention -> continuous coordinates

        inside = _draw_disc(pixels, project(centres[f]), K[0, 0] * radius / centres[f][2], (200, 60, 40))
        for side, verts, colour in (("left", left, (40, 200, 60)), ("right", right, (40, 60, 200))):
            if valid[side][f]:
                c = verts[f].mean(0)
                _draw_disc(pixels, project(c), K[0, 0] * 0.02 / c[2], colour)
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
    """A stand-in for `egophi.learn.losses.compute_losses` with the same contract, for tests.

    BCE on contact, contact-weighted L2 on the normalized magnitude, direction L2 inside
    contact, and the final-iteration vertex L1 (in decimetres).

    Returns:
      (total loss, {term name: value}).
    """
    import torch
    import torch.nn.functional as F

    terms = {}
    for m in ("left", "right", "object"):
        gt = batch[f"{m}_contact"]
        terms[f"{m}_contact"] = F.binary_cross_entropy_with_logits(out[m]["contact_logit"].float(), gt)
        weight = 1.0 + 10.0 * gt
        terms[f"{m}_mag"] = (weight * (out[m]["force_mag"].float() - batch[f"{m}_force_mag"]) ** 2).mean()
        terms[f"{m}_dir"] = ((out[m]["force_dir"].float() - batch[f"{m}_force_dir"]) ** 2).sum(-1).mul(gt).mean()
    terms["verts"] = (out["pose"][-1]["verts"].float() - batch["obj_verts"]).abs().mean() * 10.0
    total = torch.stack(list(terms.values())).sum()
    return total, {k: v.detach() for k, v in terms.items()}
