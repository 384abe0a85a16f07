"""Pictures of EgoPHI predictions, readable without the code.

One PNG per predicted frame. Its title names the sequence (or image), the frame, whether a row
is the model's prediction or the ground truth, and the model (checkpoint, config, training
step). Each row has two panels: the 224-px input image with every vertex projected and coloured
by contact probability (ground truth: 0 or 1), and a 3D view in the camera frame coloured by
force magnitude in newtons. Meshes are told apart by marker (legend below each panel); the two
colour bars sit in their own columns, so nothing covers an axis label. Prediction and ground
truth share the colour scales.

`spread_picks` chooses which frames of a split get a picture: spread over objects first, then
over each object's sequences and frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egophi.learn.data.dataset import CONTACT_KEY, FORCE_KEY, INPUT_SIZE, MESHES, MIN_DEPTH
from egophi.sim.core.camera import project
from egophi.sim.core.fileio import atomic_path
from egophi.sim.formats.sequence import SIDES

MARKERS = {"left": ("^", "left hand"), "right": ("o", "right hand"), "object": ("s", "object")}
CONTACT_CMAP, FORCE_CMAP = "coolwarm", "inferno"
NO_FORCE_RGBA = (0.6, 0.6, 0.6, 0.35)
NO_FORCE_FRACTION = 0.01  # drawn grey ("no force") below 1% of the largest magnitude shown


@dataclass(frozen=True)
class PictureInfo:
    """What the title of a picture says.

    Attributes:
      name: sequence name (dataset) or image file stem (single prediction).
      frame: frame index, or None for a single image.
      model: the model, e.g. "checkpoint.pt (tiny, step 150)".
      split: dataset split, or None.
    """

    name: str
    frame: int | None
    model: str
    split: str | None = None


def model_description(checkpoint_path, ckpt: dict) -> str:
    """"run/checkpoint.pt (config tiny, step 150)" from a loaded checkpoint."""
    path = Path(checkpoint_path)
    config = (ckpt.get("config") or {}).get("config", "?")
    step = (ckpt.get("state") or {}).get("step")
    where = f"{path.parent.name}/{path.name}" if path.parent.name else path.name
    return f"{where} (config {config}" + (f", step {step})" if step is not None else ")")


def spread_picks(index: Sequence[tuple[str, int]], objects: Sequence[str], n: int) -> set[int]:
    """Indices of `n` samples spread over objects, then over sequences and frames.

    Args:
      index: (sequence, frame) of every sample, in dataset order.
      objects: the object of every sample.
      n: pictures wanted (all samples when n >= len(index)).

    Returns:
      The chosen sample indices: objects take turns; within an object the picks are evenly
      spaced over its samples (so over its sequences and frames).
    """
    if n <= 0:
        return set()
    if n >= len(index):
        return set(range(len(index)))
    by_object: dict[str, list[int]] = {}
    for i, obj in enumerate(objects):
        by_object.setdefault(obj, []).append(i)
    quota = {o: 0 for o in by_object}
    names = list(by_object)
    k = 0
    while sum(quota.values()) < n:  # round robin: every object gets a turn before a second one
        o = names[k % len(names)]
        if quota[o] < len(by_object[o]):
            quota[o] += 1
        k += 1
    picks = set()
    for o, members in by_object.items():
        if quota[o]:
            spots = np.linspace(0, len(members) - 1, quota[o] + 2)[1:-1] if quota[o] < len(members) \
                else np.arange(len(members))
            picks |= {members[int(round(s))] for s in spots}
    return picks


def _legend_handles(meshes, with_no_force: bool, with_box: bool = False):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker=MARKERS[m][0], ls="", color="0.3", markersize=6,
                      label=MARKERS[m][1]) for m in meshes]
    if with_no_force:
        handles.append(Line2D([], [], marker="o", ls="", color=NO_FORCE_RGBA[:3],
                              alpha=0.6, markersize=5, label="no force (< 1% of max)"))
    if with_box:
        handles.append(Line2D([], [], ls="--", color="k", lw=1.0, label="object box (input)"))
    return handles


def _shown(frame: dict) -> list[str]:
    """Meshes to draw: the object and the hands present in the frame."""
    return [m for m in MESHES if m == "object" or bool(frame.get(f"{m}_valid", True))]


def _image_panel(ax, square, frame: dict, box, norm_contact) -> object:
    size = square.shape[0]
    ax.imshow(square)
    sc = None
    for m in _shown(frame):
        uv = project(frame[f"{m}_verts"], frame["K"], MIN_DEPTH)
        sc = ax.scatter(uv[:, 0], uv[:, 1], c=frame[CONTACT_KEY[m]], cmap=CONTACT_CMAP,
                        norm=norm_contact, s=7 if m != "object" else 5, marker=MARKERS[m][0],
                        linewidths=0)
    if box is not None:
        x0, y0, x1, y1 = box
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], "k--", lw=1.0)
    ax.set_xlim(0, size)
    ax.set_ylim(size, 0)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(handles=_legend_handles(_shown(frame), False, box is not None), loc="upper center",
              ncol=4, fontsize=7,
              bbox_to_anchor=(0.5, -0.01), frameon=False, handletextpad=0.3, columnspacing=0.8)
    return sc


def _force_panel(ax, frame: dict, norm_force, lims) -> object:
    from matplotlib.ticker import MaxNLocator

    sc = None
    for m in _shown(frame):
        v, mag = frame[f"{m}_verts"], frame[f"{m}_force_mag"]
        xyz = np.stack([v[:, 0], v[:, 2], -v[:, 1]], 1)  # camera frame: x right, z forward, up
        off = mag <= NO_FORCE_FRACTION * norm_force.vmax
        ax.scatter(*xyz[off].T, color=NO_FORCE_RGBA, s=2, marker=MARKERS[m][0], linewidths=0)
        sc = ax.scatter(*xyz[~off].T, c=mag[~off], cmap=FORCE_CMAP, norm=norm_force, s=9,
                        marker=MARKERS[m][0], linewidths=0)
    lo, hi = lims
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3))  # metric, not stretched
    ax.set_xlabel("x [m]", fontsize=8, labelpad=2)
    ax.set_ylabel("z (depth) [m]", fontsize=8, labelpad=2)
    ax.set_zlabel("−y (up) [m]", fontsize=8, labelpad=2)
    ax.tick_params(labelsize=6, pad=0)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.view_init(elev=18, azim=-68)
    ax.legend(handles=_legend_handles(_shown(frame), True), loc="upper center", ncol=4, fontsize=7,
              bbox_to_anchor=(0.5, 0.02), frameon=False, handletextpad=0.3, columnspacing=0.8)
    return sc


def render_prediction(path: str | Path, pred: dict, rgb: np.ndarray, info: PictureInfo,
                      gt: dict | None = None, input_size: int = INPUT_SIZE) -> None:
    """Write the PNG of one predicted frame (prediction row, and a ground-truth row if given).

    Args:
      path: output PNG.
      pred: one frame of `egophi.learn.evaluate.predict.run_model` (the `.npz` keys).
      rgb: (H, W, 3) uint8 input image at its native size.
      info: what the title says.
      gt: ground truth of the frame, or None: `{m}_contact (V,)` in {0, 1}, `{m}_force_mag (V,)`
        in N for m in left, right, object, and `obj_verts (V_O, 3)` (camera frame, m).
      input_size: side of the square model input that `pred["K"]` and `pred["box"]` refer to.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from PIL import Image

    square = np.asarray(Image.fromarray(rgb).resize((input_size, input_size), Image.BILINEAR))
    rows = [("prediction", _frame_view(pred, pred["obj_verts"], pred, predicted=True))]
    if gt is not None:
        rows.append(("ground truth", _frame_view(gt, gt["obj_verts"], pred, predicted=False)))
    fmax = max(max(float(r[f"{m}_force_mag"].max(initial=0.0)) for m in _shown(r)) for _, r in rows)
    norm_force, norm_contact = Normalize(0.0, fmax or 1.0), Normalize(0.0, 1.0)
    everything = np.concatenate([r[f"{m}_verts"] for _, r in rows for m in _shown(r)])
    xyz = np.stack([everything[:, 0], everything[:, 2], -everything[:, 1]], 1)
    pad = 0.05 * max(float(np.ptp(xyz, axis=0).max()), 1e-3)
    lims = (xyz.min(0) - pad, xyz.max(0) + pad)

    fig = plt.figure(figsize=(11.5, 4.9 * len(rows) + 1.0), dpi=100)
    grid = fig.add_gridspec(len(rows), 5, width_ratios=[1, 0.045, 0.12, 1.25, 0.045],
                            left=0.02, right=0.93, top=1 - 1.0 / fig.get_figheight(),
                            bottom=0.03, hspace=0.18, wspace=0.05)
    for r, (kind, frame) in enumerate(rows):
        ax = fig.add_subplot(grid[r, 0])
        sc_c = _image_panel(ax, square, frame, pred["box"] if kind == "prediction" else None,
                            norm_contact)
        ax.set_title(f"{kind}: contact " + ("probability" if kind == "prediction" else "labels"),
                     fontsize=10)
        ax3 = fig.add_subplot(grid[r, 3], projection="3d")
        sc_f = _force_panel(ax3, frame, norm_force, lims)
        ax3.set_title(f"{kind}: force magnitude per vertex, camera frame", fontsize=10)
    cb = fig.colorbar(sc_c, cax=fig.add_subplot(grid[:, 1]))
    cb.set_label("contact probability (ground truth: 0 or 1)", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    cb = fig.colorbar(sc_f, cax=fig.add_subplot(grid[:, 4]))
    cb.set_label("force magnitude [N]", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    where = f"{info.name}" + (f", frame {info.frame}" if info.frame is not None else "")
    where += f" ({info.split} split)" if info.split else ""
    what = "EgoPHI prediction" + (" vs ground truth" if gt is not None else " (no ground truth)")
    fig.suptitle(f"{where}: {what}\nmodel: {info.model}", fontsize=11)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _frame_view(values: dict, obj_verts: np.ndarray, pred: dict, predicted: bool) -> dict:
    """The arrays one row draws: contact, force magnitude (N) and vertices of each mesh."""
    out = {"K": pred["K"], "object_verts": obj_verts}
    for side in SIDES:
        out[f"{side}_verts"] = pred[f"{side}_verts"]  # the input hands (same in both rows)
        out[f"{side}_valid"] = bool(pred.get(f"{side}_valid", True))
    for m in MESHES:
        out[CONTACT_KEY[m]] = np.asarray(values[CONTACT_KEY[m]], np.float64)
        if predicted:
            out[f"{m}_force_mag"] = np.linalg.norm(values[FORCE_KEY[m]], axis=-1)
        else:
            out[f"{m}_force_mag"] = np.asarray(values[f"{m}_force_mag"], np.float64)
    return out
