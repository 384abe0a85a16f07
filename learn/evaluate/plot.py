"""Training curves of a run directory (`egophi-learn plot --run RUN`).

Reads the TensorBoard scalars that `learn.train.fit.fit` writes under `RUN/tb/` and draws one PNG:
the train and validation loss, the contact, force and per-iteration pose terms, the
validation contact F1, force MAE and MPV per pose iteration, and the gradient norm and learning
rate. Train curves are drawn raw (faint) and smoothed (exponential moving average).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError


def read_scalars(run: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """tag -> (steps, values) of every scalar in `RUN/tb` (later events of a step win, so a
    resumed run reads as one).

    Raises:
      InputError: no TensorBoard logs in the run directory.
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = Path(run) / "tb"
    files = sorted(tb.glob("events.out.tfevents.*")) if tb.is_dir() else []
    if not files:
        raise InputError("no TensorBoard logs (tb/events.out.tfevents.*) in the run directory", run)
    out: dict[str, dict[int, float]] = {}
    for f in files:  # one file per (re)start, in time order
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            out.setdefault(tag, {}).update({e.step: e.value for e in acc.Scalars(tag)})
    return {tag: (np.array(sorted(d)), np.array([d[k] for k in sorted(d)])) for tag, d in out.items()}


def ema(values: np.ndarray, weight: float = 0.9) -> np.ndarray:
    """Exponential moving average (TensorBoard's smoothing, bias-corrected)."""
    out, acc = np.empty(len(values)), 0.0
    for i, v in enumerate(values):
        acc = weight * acc + (1.0 - weight) * v
        out[i] = acc / (1.0 - weight ** (i + 1))
    return out


_PANELS = (  # title, y label, tags (prefix match for a trailing "*"), log scale
    ("loss", "loss", ("train/total", "val/loss"), True),
    ("contact terms (train)", "loss", ("train/contact_*",), True),
    ("force terms (train)", "loss", ("train/force_*",), True),
    ("pose vertex term per IRM iteration (train)", "mean sq. dist / (0.1 m)^2",
     ("train/pose_verts_it*",), True),
    ("contact F1 (val)", "F1", ("val/hand_contact_f1", "val/object_contact_f1",
                                "val/hand_contact_precision", "val/hand_contact_recall"), False),
    ("force MAE in contact (val)", "N", ("val/hand_force_mae_n", "val/object_force_mae_n"), False),
    ("object pose MPV per IRM iteration (val)", "mm", ("val/mpv_mm_it*",), False),
    ("gradient norm (before clipping) and learning rate", "gradient L2 norm",
     ("train/grad_norm/*", "train/lr"), True),
)


def _tags(scalars: dict, patterns) -> list[str]:
    out = []
    for p in patterns:
        out += sorted(t for t in scalars if t.startswith(p[:-1])) if p.endswith("*") else (
            [p] if p in scalars else [])
    return out


def plot_run(run: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Draw the curves of a run to a PNG (default `RUN/curves.png`); returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from egophi.sim.core.fileio import atomic_path

    scalars = read_scalars(run)
    out = Path(out) if out is not None else Path(run) / "curves.png"
    fig, axes = plt.subplots(2, 4, figsize=(20, 8.5), dpi=90)
    for ax, (title, ylabel, patterns, log) in zip(axes.flat, _PANELS):
        tags = _tags(scalars, patterns)
        if "train/lr" in tags:  # its own axis: a learning rate is not a gradient norm
            tags.remove("train/lr")
            twin = ax.twinx()
            twin.plot(*scalars["train/lr"], color="k", ls="--", lw=1.2, label="lr")
            twin.set_ylabel("learning rate")
            twin.legend(fontsize=7, loc="upper right")
        for tag in tags:
            steps, values = scalars[tag]
            label = tag if title == "loss" else tag.split("/", 1)[1]
            if tag.startswith("train/") and len(values) > 5:
                line, = ax.plot(steps, values, alpha=0.25, lw=0.8)
                ax.plot(steps, ema(values), color=line.get_color(), lw=1.5, label=label)
            else:
                ax.plot(steps, values, marker="o" if len(values) < 30 else None, ms=3, lw=1.5,
                        label=label)
        if log and tags and all(np.all(scalars[t][1] > 0) for t in tags):
            ax.set_yscale("log")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if tags:
            ax.legend(fontsize=7, loc="best")
        else:
            ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(f"EgoPHI training curves: {Path(run).resolve().name}")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return out
