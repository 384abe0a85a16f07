"""Contact, force and pose metrics of the paper's Table 2 (definitions of eth-siplab/EgoPHI).

As in the reference `compute_metrics.py`:

- every metric is computed per frame and averaged over frames; the left and right hands are
  pooled into one "hand" group (their frames together), the object is its own group;
- a frame whose ground truth has no contact is skipped (precision, recall and IoU are
  undefined there); ground-truth contact is `gt > 0.5` for the contact metrics and `gt > 0.1`
  for the force mask;
- contact: precision, recall, F1, IoU (Jaccard) of `pred > threshold`, with the fixed threshold
  0.3 for hands and the per-frame threshold `min + 0.55 (max - min)` for the object; a ratio
  with an empty denominator is 0 (sklearn's `zero_division=0`);
- force: masked MAE and RMSE of the magnitude inside the ground-truth contact, and the
  volumetric IoU `sum min(p, g) / sum max(p, g)` over all vertices (0 when both are 0);
  magnitudes are reported in newtons and in the paper's unit (normalized by the dataset maximum
  per mesh, x 100);
- pose: MPV, the mean per-vertex distance of the posed object, mm, per refinement iteration;
  with the object's symmetries also MPV-S, the smallest MPV over its symmetric copies
  (`learn.model.symmetry`; ours, not the reference's).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from egophi.sim.formats.sequence import SIDES

HAND_THRESHOLD = 0.3
OBJECT_DYNAMIC_FACTOR = 0.55
GT_CONTACT_THRESHOLD = 0.5
FORCE_MASK_THRESHOLD = 0.1
PAPER_UNIT = 100.0
CONTACT_KEYS = ("precision", "recall", "f1", "iou")


def _np(x) -> np.ndarray:
    """numpy float64 view of an array or tensor."""
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, np.float64)


def dynamic_threshold(pred: np.ndarray, factor: float = OBJECT_DYNAMIC_FACTOR) -> float:
    """Per-frame object threshold `min + factor (max - min)` of a (V,) prediction."""
    pred = _np(pred)
    return float(pred.min() + factor * (pred.max() - pred.min()))


def contact_scores(pred: np.ndarray, gt: np.ndarray, threshold: float) -> np.ndarray:
    """Precision, recall, F1 and IoU of one frame.

    Args:
      pred: (V,) predicted contact probability.
      gt: (V,) ground-truth contact (bool or probability; in contact where > 0.5).
      threshold: a vertex is predicted in contact where `pred > threshold`.

    Returns:
      (4,) precision, recall, F1, IoU; a ratio with an empty denominator is 0.
    """
    p = _np(pred) > threshold
    g = _np(gt) > GT_CONTACT_THRESHOLD
    tp = float(np.sum(p & g))
    fp = float(np.sum(p & ~g))
    fn = float(np.sum(~p & g))

    def ratio(a, b):
        return a / b if b > 0 else 0.0

    precision, recall = ratio(tp, tp + fp), ratio(tp, tp + fn)
    return np.array([precision, recall, ratio(2 * tp, 2 * tp + fp + fn), ratio(tp, tp + fp + fn)])


def masked_errors(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> tuple[float, float] | None:
    """MAE and RMSE of (V,) magnitudes inside a (V,) bool mask (finite entries); None if empty."""
    pred, gt, mask = _np(pred), _np(gt), np.asarray(mask, bool)
    keep = mask & np.isfinite(pred) & np.isfinite(gt)
    if not keep.any():
        return None
    err = pred[keep] - gt[keep]
    return float(np.abs(err).mean()), float(np.sqrt(np.mean(err ** 2)))


def volumetric_iou(pred: np.ndarray, gt: np.ndarray) -> float | None:
    """`sum min(p, g) / sum max(p, g)` over finite vertices; 0 if the union is 0, None if none."""
    pred, gt = _np(pred), _np(gt)
    keep = np.isfinite(pred) & np.isfinite(gt)
    if not keep.any():
        return None
    union = np.maximum(pred[keep], gt[keep]).sum()
    return float(np.minimum(pred[keep], gt[keep]).sum() / (union + 1e-8)) if union > 0 else 0.0


def mpv_mm(pred_verts: np.ndarray, gt_verts: np.ndarray) -> np.ndarray:
    """(B,) mean per-vertex distance, mm, of (B,V,3) predicted and ground-truth vertices (m)."""
    return np.linalg.norm(_np(pred_verts) - _np(gt_verts), axis=-1).mean(-1) * 1000.0


@dataclass
class MetricAccumulator:
    """Collects per-frame metrics of batches and averages them over frames.

    Args:
      force_scale: mesh -> newtons per normalized unit (the dataset maximum per mesh).

    `add` takes normalized magnitudes; newtons come from `force_scale`.
    """

    force_scale: dict[str, float]
    contact_rows: dict[str, list] = field(default_factory=lambda: {"hand": [], "object": []})
    force_rows: dict[str, list] = field(default_factory=lambda: {"hand": [], "object": []})
    mpv_rows: list = field(default_factory=list)
    mpv_sym_rows: list = field(default_factory=list)

    def add(self, mesh: str, pred_contact, pred_mag, gt_contact, gt_mag) -> None:
        """Add a batch of one mesh.

        Args:
          mesh: "left", "right" or "object".
          pred_contact: (B,V) predicted contact probability.
          pred_mag: (B,V) predicted force magnitude, normalized units.
          gt_contact: (B,V) ground-truth contact.
          gt_mag: (B,V) ground-truth force magnitude, normalized units.
        """
        group = "hand" if mesh in SIDES else "object"
        scale = float(self.force_scale[mesh])
        pc, pm, gc, gm = (np.atleast_2d(_np(a)) for a in (pred_contact, pred_mag, gt_contact, gt_mag))
        for b in range(len(pc)):
            if np.any(gc[b] > GT_CONTACT_THRESHOLD):
                thr = HAND_THRESHOLD if group == "hand" else dynamic_threshold(pc[b])
                self.contact_rows[group].append(contact_scores(pc[b], gc[b], thr))
            mask = gc[b] > FORCE_MASK_THRESHOLD
            if not mask.any():
                continue
            newton = masked_errors(pm[b] * scale, gm[b] * scale, mask)
            paper = masked_errors(pm[b] * PAPER_UNIT, gm[b] * PAPER_UNIT, mask)
            viou = volumetric_iou(pm[b] * PAPER_UNIT, gm[b] * PAPER_UNIT)
            if newton is not None:
                self.force_rows[group].append([*newton, *paper, np.nan if viou is None else viou])

    def add_pose(self, iteration_verts: list, gt_verts, symmetric: dict | None = None) -> None:
        """Add a batch's object poses: a list over iterations of (B,V,3), and the (B,V,3) truth.

        `symmetric`: optional {`gt_rot` (B,3,3), `gt_trans` (B,3), `template` (B,V,3),
        `symmetries` (G,3,3)} for MPV-S (`learn.model.symmetry.mpv_sym_mm`).
        """
        self.mpv_rows.append(np.stack([mpv_mm(v, gt_verts) for v in iteration_verts], axis=1))
        if symmetric is not None:
            from egophi.learn.model.symmetry import mpv_sym_mm

            args = {k: _np(v) for k, v in symmetric.items()}
            self.mpv_sym_rows.append(np.stack([
                mpv_sym_mm(_np(v), args["gt_rot"], args["gt_trans"], args["template"],
                           args["symmetries"]) for v in iteration_verts], axis=1))

    def summary(self) -> dict:
        """Frame-averaged metrics: `{hand,object}_contact`, `{hand,object}_force`, `mpv_mm`."""
        out = {}
        for group in ("hand", "object"):
            rows = np.array(self.contact_rows[group]).reshape(-1, 4)
            out[f"{group}_contact"] = {"frames": len(rows), **{
                k: float(rows[:, i].mean()) if len(rows) else None for i, k in enumerate(CONTACT_KEYS)}}
            rows = np.array(self.force_rows[group]).reshape(-1, 5)
            keys = ("mae_n", "rmse_n", "mae_x100", "rmse_x100", "viou")
            out[f"{group}_force"] = {"frames": len(rows), **{
                k: float(np.nanmean(rows[:, i])) if len(rows) else None for i, k in enumerate(keys)}}
        if self.mpv_rows:
            out["mpv_mm"] = [float(x) for x in np.concatenate(self.mpv_rows).mean(0)]
        if self.mpv_sym_rows:
            out["mpv_sym_mm"] = [float(x) for x in np.concatenate(self.mpv_sym_rows).mean(0)]
        return out


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(results: dict[str, dict], title: str = "") -> str:
    """The paper's Table 2 layout, one row per model, as fixed-width text.

    Args:
      results: row name -> `MetricAccumulator.summary()`.
      title: a first line.

    Returns:
      The table, with force errors in N and in the paper's unit (x100 normalized), vIoU x 100.
    """
    force_cols = f"{'MAE N':>6} {'RMSE N':>6} {'MAE u':>6} {'RMSE u':>6} {'vIoU':>5}"
    contact_cols = f"{'P':>6} {'R':>6} {'F1':>6} {'IoU':>6}"
    sub = f"{'model':<12} | {force_cols} | {force_cols} | {contact_cols} | {contact_cols}"
    wf, wc = len(force_cols), len(contact_cols)
    head = (f"{'':<12} | {'hand force':^{wf}} | {'object force':^{wf}} | {'hand contact':^{wc}} | "
            f"{'object contact':^{wc}}")
    lines = [title] if title else []
    lines += [head, sub, "-" * len(sub)]
    for name, m in results.items():
        cells = []
        for group in ("hand", "object"):
            f = m[f"{group}_force"]
            viou = None if f["viou"] is None else 100 * f["viou"]
            cells.append(" ".join(_fmt(f[k], "6.2f") for k in ("mae_n", "rmse_n", "mae_x100", "rmse_x100"))
                         + f" {_fmt(viou, '5.1f')}")
        for group in ("hand", "object"):
            c = m[f"{group}_contact"]
            cells.append(" ".join(_fmt(c[k], "6.3f") for k in CONTACT_KEYS))
        lines.append(f"{name:<12} | " + " | ".join(cells))
    lines.append("N: newtons; u: the paper's unit (magnitude / dataset max per mesh x 100); vIoU x 100")
    for name, m in results.items():
        for key, label in (("mpv_mm", "MPV"), ("mpv_sym_mm", "MPV-S, symmetry-aware")):
            if m.get(key):
                lines.append(f"{label} (mm) per iteration, {name}: "
                             + ", ".join(f"{x:.1f}" for x in m[key]))
    return "\n".join(lines)
