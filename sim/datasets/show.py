"""Pictures of contact and force labels (or predictions): the image beside 3D views.

`show_frame` draws, left to right: the egocentric RGB image with the projected in-contact
vertices overlaid (coloured by force magnitude), a 3D view of the hands and the object coloured
by contact, and the same view coloured by force magnitude, with one colour bar in newtons shared
by the overlay and the force view. It takes plain arrays, so `egophi-learn predict` can draw its
predictions with it; `show_dataset_frame` reads one frame of a learning dataset.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from egophi.sim.formats.label_schema import EQ_STATUS, EQ_WRENCH, key_of
from egophi.sim.formats.sequence import SIDES

FIGSIZE = (15.0, 5.6)  # inches
DPI = 100  # the PNG is FIGSIZE * DPI pixels: 1500 × 560

# Base colours of the meshes in the contact view (RGB); contact is drawn in red over them.
_BASE = {"left": (0.55, 0.70, 0.90), "right": (0.95, 0.75, 0.55), "object": (0.75, 0.75, 0.75)}
_CONTACT_RGB = np.array([0.85, 0.1, 0.1])


def _face_shading(verts: np.ndarray, faces: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Lambert-like shading factor per face (T,) for a light along the view direction."""
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return 0.45 + 0.55 * np.abs(n @ view)


def _to_plot(points: np.ndarray) -> np.ndarray:
    """Camera frame (x right, y down, z forward) → plot axes (x right, depth, up)."""
    return np.stack([points[..., 0], points[..., 2], -points[..., 1]], axis=-1)


def _draw_meshes(ax, meshes: dict, values: str, cmap, norm) -> None:
    """All meshes in ONE collection, so matplotlib depth-sorts their faces together; hands are
    drawn semi-transparent so that contact on the object behind them stays visible."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    polys, rgba = [], []
    view = np.array([0.0, 1.0, 0.3]) / np.linalg.norm([0.0, 1.0, 0.3])
    for name, (verts, faces, contact, force) in meshes.items():
        pts = _to_plot(np.asarray(verts, np.float64))
        faces = np.asarray(faces)
        shade = _face_shading(pts, faces, view)[:, None]
        if values == "contact":
            c = np.asarray(contact, np.float64)[faces].max(1)[:, None]
            base = np.asarray(_BASE.get(name, _BASE["object"]))
            rgb = (1 - c) * base + c * _CONTACT_RGB
        else:
            # Faces without force keep a neutral grey so the loaded regions stand out.
            mag = _magnitude(force)[faces].max(1)
            rgb = np.where((mag > 0)[:, None], np.asarray(cmap(norm(mag)))[:, :3], 0.82)
            c = (mag > 0).astype(float)[:, None]
        alpha = 1.0 if name == "object" else 0.75
        a = np.where(c > 0, 1.0, alpha)
        polys.append(pts[faces])
        rgba.append(np.concatenate([np.clip(rgb * shade, 0, 1), a], axis=1))
    ax.add_collection3d(Poly3DCollection(np.concatenate(polys), facecolors=np.concatenate(rgba),
                                         linewidths=0))
    pts = np.concatenate([p.reshape(-1, 3) for p in polys])
    centre = 0.5 * (pts.min(0) + pts.max(0))
    half = 0.5 * float((pts.max(0) - pts.min(0)).max()) + 1e-3
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=20, azim=-70)  # roughly from behind the camera, a little to the side
    ax.set_axis_off()


def _legend(meshes: dict, contact: bool) -> list:
    """Legend patches: each mesh's base colour and contact red (contact view), or the grey of
    faces without force (force view; the colour bar explains the rest)."""
    from matplotlib.patches import Patch

    names = {"left": "left hand", "right": "right hand", "object": "object"}
    if not contact:
        return [Patch(color=(0.82, 0.82, 0.82), label="no force")]
    return ([Patch(color=_BASE.get(n, _BASE["object"]), label=names.get(n, n)) for n in meshes]
            + [Patch(color=_CONTACT_RGB, label="in contact")])


def _magnitude(force) -> np.ndarray:
    f = np.asarray(force, np.float64)
    return np.linalg.norm(f, axis=-1) if f.ndim == 2 else f


def _draw_arrows(ax, arrows: dict, meshes: dict) -> None:
    """Tangential force arrows in a 3D view, the longest a quarter of the scene's extent."""
    pts = np.concatenate([_to_plot(np.asarray(v, np.float64)) for v, *_ in meshes.values()])
    extent = float((pts.max(0) - pts.min(0)).max())
    vecs = [np.asarray(v, np.float64) for _, v in arrows.values()]
    top = max([np.linalg.norm(v, axis=1).max() for v in vecs if len(v)] + [0.0])
    if not top > 0:
        return
    for origin, vec in arrows.values():
        if not len(vec):
            continue
        o = _to_plot(np.asarray(origin, np.float64))
        d = _to_plot(np.asarray(vec, np.float64)) * (0.25 * extent / top)
        ax.quiver(o[:, 0], o[:, 1], o[:, 2], d[:, 0], d[:, 1], d[:, 2], color="#00a0a0",
                  linewidths=0.8, arrow_length_ratio=0.25)
    ax.text2D(0.02, 0.02, f"arrows: tangential force (longest {top:.3g} N)", fontsize=8,
              transform=ax.transAxes)


def show_frame(image: np.ndarray, K: np.ndarray, meshes: dict, out_png: str | os.PathLike,
               title: str | None = None, force_max: float | None = None,
               contact_threshold: float = 0.5, arrows: dict | None = None) -> Path:
    """Draw one frame: image with contact overlay, 3D contact view, 3D force view.

    Args:
      image: (H,W,3) uint8 RGB.
      K: (3,3) intrinsics in pixels of `image`.
      meshes: name ("left", "right", "object", ...) -> (verts (V,3) camera frame, metres;
        faces (T,3); contact (V,) bool or probability; force (V,3) newtons or (V,) magnitude).
      out_png: output path (written atomically).
      title: figure title.
      force_max: top of the colour bar in N (default: the largest magnitude shown, ≥ 0.01 N).
      contact_threshold: contact probability above which a vertex is drawn as in contact.
      arrows: optional name -> (points (N,3) camera frame, vectors (N,3) N), drawn as arrows in
        the force view (the tangential component of equilibrium forces).

    Returns:
      The path written.

    Raises:
      ValueError: mismatched array shapes.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors

    from egophi.sim.core.camera import project
    from egophi.sim.core.fileio import atomic_path

    for name, (verts, _, contact, force) in meshes.items():
        v = np.asarray(verts)
        if v.ndim != 2 or v.shape[1] != 3 or len(np.asarray(contact)) != len(v) or len(np.asarray(force)) != len(v):
            raise ValueError(f"mesh {name!r}: verts (V,3), contact (V,) and force (V,[3]) must agree")
    mags = [_magnitude(f) for (_, _, _, f) in meshes.values()]
    top = force_max if force_max is not None else max([m.max() for m in mags if m.size] + [0.01])
    norm = colors.Normalize(vmin=0.0, vmax=float(top))
    cmap = matplotlib.colormaps["plasma"]

    fig = plt.figure(figsize=FIGSIZE, dpi=DPI)
    ax_img = fig.add_axes([0.01, 0.05, 0.30, 0.78])
    ax_img.imshow(image)
    h, w = image.shape[:2]
    for verts, _, contact, force in meshes.values():
        inside = np.asarray(contact, np.float64) > contact_threshold
        v = np.asarray(verts, np.float64)[inside]
        if not len(v):
            continue
        uv = project(v, K)
        ok = (v[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        ax_img.scatter(uv[ok, 0], uv[ok, 1], s=7, c=_magnitude(force)[inside][ok], cmap=cmap,
                       norm=norm, edgecolors="white", linewidths=0.2)
    ax_img.set_xlim(0, w)
    ax_img.set_ylim(h, 0)
    ax_img.set_axis_off()
    ax_img.set_title("image + in-contact vertices (colour: force, N)", fontsize=10)

    ax_c = fig.add_axes([0.32, 0.07, 0.30, 0.76], projection="3d")
    _draw_meshes(ax_c, meshes, "contact", cmap, norm)
    ax_c.set_title("contact", fontsize=10)
    ax_c.legend(handles=_legend(meshes, contact=True), loc="lower center", ncol=4, fontsize=8,
                frameon=False, bbox_to_anchor=(0.5, -0.06))
    ax_f = fig.add_axes([0.63, 0.07, 0.30, 0.76], projection="3d")
    _draw_meshes(ax_f, meshes, "force", cmap, norm)
    ax_f.set_title("force magnitude per vertex" + (" + tangential force (arrows)" if arrows else ""),
                   fontsize=10)
    if arrows:
        _draw_arrows(ax_f, arrows, meshes)
    ax_f.legend(handles=_legend(meshes, contact=False), loc="lower center", ncol=4, fontsize=8,
                frameon=False, bbox_to_anchor=(0.5, -0.06))
    cax = fig.add_axes([0.945, 0.12, 0.012, 0.66])
    bar = fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax)
    bar.set_label("force magnitude [N] (image overlay and right view)")
    if title:
        fig.suptitle(title, fontsize=11)
    out_png = Path(out_png)
    with atomic_path(out_png, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    plt.close(fig)
    return out_png


def tangential_arrows(labels, seq, frame: int, world2cam: np.ndarray) -> dict:
    """side -> (in-contact vertices (N,3) camera frame, tangential equilibrium forces (N,3)).

    The normal of a vertex is the direction of its penalty force; empty without `*_force_eq`.
    """
    from egophi.sim.core.camera import transform_points

    out = {}
    for side in SIDES:
        eq = labels.extra.get(key_of(side, "force", True))
        if eq is None or not getattr(seq, f"{side}_valid")[frame]:
            continue
        pen = np.asarray(labels.hand(side)[0][frame], np.float64)
        f = np.asarray(eq[frame], np.float64)
        mag = np.linalg.norm(pen, axis=1)
        keep = (mag > 0) & np.any(f != 0, axis=1)
        n = pen[keep] / mag[keep, None]
        t = f[keep] - np.sum(f[keep] * n, 1, keepdims=True) * n
        pts = transform_points(world2cam, getattr(seq, f"{side}_verts")[frame][keep])
        out[side] = (pts, t @ np.asarray(world2cam)[:3, :3].T)
    return out


def show_dataset_frame(dataset: str | os.PathLike, sequence: str, frame: int,
                       out_png: str | os.PathLike, forces: str = "auto") -> Path:
    """Draw one frame of a learning dataset (image, labels, camera from the dataset files).

    Args:
      dataset: dataset directory.
      sequence: sequence name.
      frame: frame index.
      out_png: output path.
      forces: "penalty" (the penalty labels), "equilibrium" (`egophi-sim balance` labels, with
        their tangential components as arrows) or "auto" (equilibrium when present).

    Returns:
      The path written.

    Raises:
      InputError: missing files, unknown sequence, frame out of range, no camera.
    """
    from PIL import Image

    from egophi.sim.core.camera import transform_points
    from egophi.sim.core.errors import InputError
    from egophi.sim.formats.dataset import DatasetLayout, read_dataset_info
    from egophi.sim.formats.labels import read_labels
    from egophi.sim.formats.sequence import read_sequence
    from egophi.sim.objects.load import load_object

    layout = DatasetLayout(dataset)
    info = read_dataset_info(dataset)
    if sequence not in info.sequences():
        raise InputError(f"no sequence {sequence!r} in dataset.json", layout.info_path)
    seq = read_sequence(layout.sequence(sequence))
    if not 0 <= frame < seq.num_frames:
        raise InputError(f"frame {frame} out of range (sequence has {seq.num_frames} frames)",
                         layout.sequence(sequence))
    labels = read_labels(layout.labels(sequence))
    has_eq = key_of("left", "force", True) in labels.extra
    if forces == "equilibrium" and not has_eq:
        raise InputError("no equilibrium labels (run egophi-sim balance)", layout.labels(sequence))
    use_eq = forces == "equilibrium" or (forces == "auto" and has_eq)
    image_path = layout.image(sequence, frame)
    if not image_path.is_file():
        raise InputError("image not found", image_path)
    try:
        image = np.asarray(Image.open(image_path).convert("RGB"))
    except OSError as e:
        raise InputError(f"unreadable image ({e})", image_path) from None
    K = seq.K if seq.K is not None else (np.asarray(info.K) if info.K is not None else None)
    if K is None:
        raise InputError("no camera intrinsics (K) in the sequence or dataset.json", layout.sequence(sequence))
    world2cam = seq.world2cam[frame] if seq.world2cam is not None else np.eye(4)
    obj = load_object(layout.resolve_object(info, seq.object))
    meshes = {}
    for side in SIDES:
        if not getattr(seq, f"{side}_valid")[frame]:
            continue
        force, contact, _ = labels.hand(side)
        if use_eq:
            force = labels.extra[key_of(side, "force", True)]
        verts = transform_points(world2cam, getattr(seq, f"{side}_verts")[frame])
        meshes[side] = (verts, getattr(seq, f"{side}_faces"), contact[frame], force[frame])
    posed = obj.pose(seq.object_arti[frame:frame + 1], seq.object_rot[frame:frame + 1],
                     seq.object_trans[frame:frame + 1])[0]
    meshes["object"] = (transform_points(world2cam, posed), obj.faces,
                        labels.object_contact[frame], labels.object_force[frame])
    total = float(np.linalg.norm(labels.object_force[frame].sum(0)))
    hand_sum = float(np.linalg.norm(sum(labels.hand(s)[0][frame].sum(0) for s in SIDES)))
    counts = ", ".join(f"{n} {int(c[frame].sum())}" for n, c in
                       (("left", labels.left_contact), ("right", labels.right_contact),
                        ("object", labels.object_contact)))
    meta = labels.meta or {}
    law = (f"backend {meta.get('backend', '?')}, k {meta.get('k', float('nan')):g} N/m, "
           f"δ {1000 * meta.get('delta', float('nan')):g} mm, τ {1000 * meta.get('tau', float('nan')):g} mm")
    title = (f"{sequence}, frame {frame}: ground-truth labels ({law})\n"
             f"object {seq.object}; in-contact vertices: {counts}; |Σ hand force| {hand_sum:.1f} N, "
             f"|Σ object force| {total:.1f} N (Newton's third law)")
    arrows = None
    if use_eq:
        status = int(labels.extra[EQ_STATUS][frame])
        required = float(np.linalg.norm(labels.extra[EQ_WRENCH][frame][:3]))
        title = (f"{sequence}, frame {frame}: equilibrium labels (egophi-sim balance)\n"
                 f"object {seq.object}; required |F| = {required:.2f} N, "
                 f"{'balanced' if status == 0 else f'NOT balanced (status {status})'}; {law}")
        arrows = tangential_arrows(labels, seq, frame, world2cam)
    return show_frame(image, K, meshes, out_png, title=title, arrows=arrows)
