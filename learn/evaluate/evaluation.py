"""Evaluation of a split: the paper's Table 2 metrics for the model and reference predictors.

Rows of `evaluate_split` (all scored on the same frames by `learn.model.metrics.MetricAccumulator`):

- `EgoPHI`: the network of a checkpoint (with the MPV and the symmetry-aware MPV-S of every
  pose iteration);
- `EgoPHI+fit` (`fit_pose`): the same network with its last pose refined against the object
  mask and the hands (`learn.evaluate.pose_fit`, not learned), and its force stage run again at that
  pose; its MPV list is the refinement's iterations followed by the fit;
- `constant`: the train split's per-vertex contact frequency and mean force
  (`learn.evaluate.baselines.constant_prediction`);
- `proximity`: the geometric label rule under the network's *predicted* object pose (under the
  ground-truth pose when there is no checkpoint);
- `oracle`: the same rule under the *ground-truth* object pose (`--oracle`; with a checkpoint).
  It bounds what geometry alone gives, and the gap between `proximity` and `oracle` is what the
  pose error costs.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from egophi.learn.data.dataset import CONTACT_KEY, MESHES, to_device
from egophi.sim.formats.sequence import SIDES


def _add_proximity(acc, batch: dict, faces: dict, obj_verts: np.ndarray, stats) -> None:
    """Score the proximity rule of every frame of a batch under `obj_verts` (B,V,3)."""
    from egophi.learn.evaluate.baselines import proximity_frame

    for b in range(len(batch["meta"])):
        pred = proximity_frame(
            {s: batch[f"{s}_verts"][b].numpy() for s in SIDES}, faces,
            {s: bool(batch[f"{s}_valid"][b]) for s in SIDES}, obj_verts[b], faces["object"])
        for m in MESHES:
            mag = np.linalg.norm(pred[m]["force"], axis=-1) / stats.force_scale[m]
            acc.add(m, pred[m]["contact"][None], mag[None],
                    batch[CONTACT_KEY[m]][b:b + 1], batch[f"{m}_force_mag"][b:b + 1])


def _symmetric(batch: dict, cache: dict) -> dict:
    """The `symmetric` argument of `MetricAccumulator.add_pose` for a batch (one object)."""
    from egophi.learn.model.symmetry import symmetry_rotations

    name = batch["object"]
    if name not in cache:
        cache[name] = symmetry_rotations(batch["obj_template"][0].numpy())
    return {"gt_rot": batch["obj_rot"], "gt_trans": batch["obj_trans"],
            "template": batch["obj_template"], "symmetries": cache[name]}


def _add_fitted(acc, model, batch: dict, out: dict, ds, dev, cfg, sym: dict) -> None:
    """Fit each frame's last pose (`predict.refine_poses`) and score the rerun force stage."""
    from egophi.learn.evaluate.predict import refine_poses

    masks = [ds.object_mask(seq, frame) for seq, frame in batch["meta"]]
    for (seq, frame), mask in zip(batch["meta"], masks, strict=True):
        if not mask.any():
            print(f"egophi-learn: {seq} frame {frame}: empty object mask, pose fit skipped")
    again, fits = refine_poses(model, batch, out, masks, ds.faces(batch["meta"][0][0])["object"],
                               dev, cfg)
    for m in MESHES:
        acc.add(m, again[m]["contact"], again[m]["force_mag"], batch[CONTACT_KEY[m]],
                batch[f"{m}_force_mag"])
    last = out["pose"][-1]["verts"].float().cpu().numpy()
    fitted = np.stack([last[b] if f is None else f.verts for b, f in enumerate(fits)])
    acc.add_pose([p["verts"] for p in out["pose"]] + [fitted], batch["obj_verts"], sym)


def evaluate_split(data: str | os.PathLike, split: str, checkpoint: str | os.PathLike | None = None, *,
                   batch_size: int = 8, device: str = "auto", workers: int = 0,
                   proximity: bool = True, oracle: bool = True, stride: int = 1,
                   fit_pose: bool = False, fit_config=None) -> dict:
    """The paper's Table 2 metrics on a split for the model and the reference rows.

    Args:
      data: dataset directory.
      split: split to evaluate ("test", "ood", ...).
      checkpoint: a checkpoint, or None to score the baselines alone (proximity under the
        ground-truth pose, statistics from the dataset's train split).
      batch_size: frames per batch.
      device: "auto", "cpu" or "cuda".
      workers: DataLoader workers.
      proximity: also run the (CPU, per-frame) proximity baseline.
      oracle: with a checkpoint and `proximity`, also the proximity rule under the ground-truth
        pose (row `oracle`).
      stride: score every `stride`-th frame of each sequence (neighbouring frames are nearly
        alike; the proximity rows cost ~a second of CPU per frame).
      fit_pose: with a checkpoint, also the row `EgoPHI+fit` (needs the dataset's object
        masks; ~5 CPU-seconds per frame).
      fit_config: `learn.evaluate.pose_fit.FitConfig` of that row (default settings if None).

    Returns:
      {"split", "frames", "checkpoint", "force_scale", "results": {row: summary},
       "seconds": {"setup", "model", "baselines", "total"}} (wall seconds: loading the checkpoint
      and the split, the network's forward passes (and pose fits), the reference rows).
    """
    from tqdm import tqdm

    from egophi.learn.data.dataset import INPUT_SIZE, EgoPHIDataset, compute_stats, make_loader
    from egophi.learn.evaluate.baselines import constant_prediction
    from egophi.learn.evaluate.predict import _model_batch
    from egophi.learn.model.metrics import MetricAccumulator
    from egophi.learn.train.checkpoint import load_checkpoint, model_from_checkpoint
    from egophi.learn.train.run_config import resolve_device

    t_start = time.perf_counter()
    dev = resolve_device(device)
    model, size = None, INPUT_SIZE
    if checkpoint is not None:
        model, stats, model_cfg = model_from_checkpoint(load_checkpoint(checkpoint), dev)
        size = model_cfg.image_size
    else:
        stats = compute_stats(data)
    oracle = oracle and proximity and model is not None
    fit_pose = fit_pose and model is not None
    ds = EgoPHIDataset(data, split, stats, input_size=size, stride=stride)
    loader, _ = make_loader(ds, batch_size, shuffle=False, workers=workers, device=dev)
    names = ((["EgoPHI"] if model is not None else []) + (["EgoPHI+fit"] if fit_pose else [])
             + ["constant"]
             + (["proximity"] if proximity else []) + (["oracle"] if oracle else []))
    rows = {name: MetricAccumulator(stats.force_scale) for name in names}
    symmetries: dict[str, np.ndarray] = {}  # per object, from its first frame's template
    secs = {"setup": time.perf_counter() - t_start, "model": 0.0, "baselines": 0.0}
    for batch in tqdm(loader, desc=f"evaluate {split}", disable=None):
        gt_c = {m: batch[CONTACT_KEY[m]] for m in MESHES}
        gt_f = {m: batch[f"{m}_force_mag"] for m in MESHES}
        obj_verts = batch["obj_verts"].numpy()
        t = time.perf_counter()
        if model is not None:
            with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.type == "cuda"):
                out = model(to_device(_model_batch(batch), dev))
            for m in MESHES:
                rows["EgoPHI"].add(m, out[m]["contact"], out[m]["force_mag"], gt_c[m], gt_f[m])
            sym = _symmetric(batch, symmetries)
            rows["EgoPHI"].add_pose([p["verts"] for p in out["pose"]], batch["obj_verts"], sym)
            obj_verts = out["pose"][-1]["verts"].float().cpu().numpy()
            if fit_pose:
                _add_fitted(rows["EgoPHI+fit"], model, batch, out, ds, dev, fit_config, sym)
        secs["model"] += time.perf_counter() - t  # obj_verts' copy to the host waited for the device
        t = time.perf_counter()
        const = constant_prediction(stats, batch["object"], len(batch["meta"]), batch["obj_template"].shape[1])
        for m in MESHES:
            rows["constant"].add(m, const[m]["contact"], const[m]["force_mag"], gt_c[m], gt_f[m])
        if proximity:
            faces = ds.faces(batch["meta"][0][0])
            _add_proximity(rows["proximity"], batch, faces, obj_verts, stats)
            if oracle:
                _add_proximity(rows["oracle"], batch, faces, batch["obj_verts"].numpy(), stats)
        secs["baselines"] += time.perf_counter() - t
    secs["total"] = time.perf_counter() - t_start
    return {"split": split, "frames": len(ds), "checkpoint": None if checkpoint is None else str(checkpoint),
            "force_scale": dict(stats.force_scale),
            "results": {name: acc.summary() for name, acc in rows.items()},
            "seconds": {k: round(v, 2) for k, v in secs.items()}}
