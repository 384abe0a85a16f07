"""Inference: per-vertex contact, force and the object pose, from a checkpoint.

Inputs of a single prediction (`egophi-learn predict --image ...`):

- IMG: an RGB image (any PIL format);
- NAME_OR_DIR: a built-in object name or an object template directory;
- HANDS.npz: `left_verts (VL,3)`, `right_verts (VR,3)` camera frame, m; optional `left_valid`,
  `right_valid` (bool) and `left_faces`, `right_faces` (T,3) (default: the training hands'
  topology stored in the checkpoint);
- K.json: `{"K": [[...], [...], [...]], "image_size": [W, H]}` (K in pixels of image_size);
- optional `--box x0 y0 x1 y1` (object box in image pixels; enlarged by 10% as in training;
  the whole image without it) and `--arti A` (articulation, rad);
- with `--fit-pose`, `--mask MASK.png` (the visible object, nonzero pixels; image size).

Each prediction is written as `NAME.npz` with the keys below and a picture `NAME.png`:

| key | shape | meaning |
|---|---|---|
| `{m}_contact` | (V,) | contact probability, m in left, right, object |
| `{m}_force` | (V,3) | force, N |
| `{m}_force_normalized` | (V,3) | force in normalized units (x force_scale = N) |
| `{m}_force_mag` | (V,) | predicted force magnitude, N |
| `obj_rot`, `obj_trans` | (3,3), (3,) | final object pose, camera frame |
| `obj_verts` | (V_O,3) | posed object vertices, camera frame, m |
| `obj_rot_iters`, `obj_trans_iters` | (I,3,3), (I,3) | pose after each refinement iteration |
| `pose_fitted` | () bool | with `--fit-pose`: `obj_*` are the test-time fit's (`learn.evaluate.pose_fit`) and the per-vertex outputs come from the force stage rerun there; False where the mask was empty |
| `left_verts`, `right_verts` | (V,3) | the input hands, camera frame, m |
| `left_valid`, `right_valid` | () bool | whether the hand is present (its outputs are meaningless if not) |
| `K`, `box` | (3,3), (4,) | intrinsics and box in pixels of the model input (224 px, or `ModelConfig.image_size`) |
| `force_scale` | (3,) | N per normalized unit of left, right, object |
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from egophi.learn.data.dataset import (
    CONTACT_KEY,
    FORCE_KEY,
    INPUT_SIZE,
    MESHES,
    DatasetStats,
    batch_stats,
    enlarge_box,
    image_tensor,
    load_object_template,
    load_rgb,
    mesh_edges,
    rescale_intrinsics,
    scale_box,
    template_at,
    to_device,
)
from egophi.learn.evaluate.pictures import (
    PictureInfo,
    model_description,
    render_prediction,
    spread_picks,
)
from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import load_json, load_npz, save_npz
from egophi.sim.formats.sequence import SIDES


def read_intrinsics(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(K (3,3), image_size (2,) W, H) of a K.json; `InputError` naming the file otherwise."""
    path = Path(path)
    raw = load_json(path, missing="intrinsics file not found")
    missing = [k for k in ("K", "image_size") if k not in raw]
    if missing:
        raise InputError(f"missing key(s) {missing}", path)
    try:
        K = np.asarray(raw["K"], np.float64).reshape(3, 3)
        size = np.asarray(raw["image_size"], np.float64).reshape(2)
    except (ValueError, TypeError):
        raise InputError("K must be 3x3 and image_size [W, H]", path) from None
    if not np.all(np.isfinite(K)) or np.any(size <= 0) or K[2, 2] == 0:
        raise InputError("K must be finite with K[2][2] != 0 and image_size positive", path)
    return K, size


def read_hands(path: str | os.PathLike, stats: DatasetStats) -> dict[str, np.ndarray]:
    """Hand vertices of a HANDS.npz, checked against the vertex counts the model was trained on."""
    raw = load_npz(path)
    out = {}
    for side in SIDES:
        key = f"{side}_verts"
        if key not in raw:
            raise InputError(f"missing key {key!r}", path)
        try:
            verts = np.asarray(raw[key], np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{key} is not numeric (dtype {raw[key].dtype})", path) from None
        want = len(stats.hand_contact_freq[side])
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise InputError(f"{key} has shape {verts.shape}, expected ({want}, 3)", path)
        if len(verts) != want:
            raise InputError(f"{key} has {len(verts)} vertices, the checkpoint's hand has {want}", path)
        if not np.all(np.isfinite(verts)):
            raise InputError(f"{key} has non-finite values", path)
        out[key] = verts
        valid = raw.get(f"{side}_valid")
        out[f"{side}_valid"] = bool(np.asarray(valid).reshape(-1)[0]) if valid is not None and np.size(valid) else True
        faces = raw.get(f"{side}_faces")
        if faces is not None:
            faces = np.asarray(faces)
            if (faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer)
                    or faces.min(initial=0) < 0 or faces.max(initial=0) >= len(verts)):
                raise InputError(f"{side}_faces must be (T,3) integers indexing {side}_verts", path)
        out[f"{side}_faces"] = faces
    return out


def read_mask(path: str | os.PathLike, input_size: int) -> np.ndarray:
    """(S,S) bool mask of an image file (pixels > 127), resized to the model input."""
    from PIL import Image

    rgb = load_rgb(Path(path))  # InputError naming the file if it is not an image
    mask = Image.fromarray(((rgb.max(axis=-1) > 127) * 255).astype(np.uint8))
    return np.asarray(mask.resize((input_size, input_size), Image.NEAREST)) > 127


def single_batch(image: str | os.PathLike, obj_ref: str, hands: str | os.PathLike,
                 intrinsics: str | os.PathLike, stats: DatasetStats, hand_edges: dict[str, np.ndarray],
                 box: list[float] | None = None, arti: float = 0.0,
                 input_size: int = INPUT_SIZE) -> dict:
    """A batch of one frame from the single-prediction inputs (see the module docstring).

    Args:
      image: image path.
      obj_ref: built-in object name or template directory.
      hands: HANDS.npz path.
      intrinsics: K.json path.
      stats: the checkpoint's train statistics (vertex counts, force scales).
      hand_edges: "left"/"right" -> (2,E) hand edges (the checkpoint's, unless HANDS.npz has faces).
      box: object box x0, y0, x1, y1 in image pixels, or None for the whole image.
      arti: articulation, rad.
      input_size: the model's square input side, pixels (`ModelConfig.image_size`).

    Raises:
      InputError: any unreadable or inconsistent input, naming the file.
    """
    K, size = read_intrinsics(intrinsics)
    rgb = load_rgb(Path(image))
    hand = read_hands(hands, stats)
    obj = load_object_template(obj_ref)
    template = template_at(obj, float(arti))
    square = (input_size, input_size)
    if box is None:
        box224 = np.array([0.0, 0.0, input_size, input_size])
    else:
        box224 = enlarge_box(scale_box(np.asarray(box, np.float64), size, square), 1.1, square)
    name = getattr(obj, "name", Path(obj_ref).name)
    edges = {}
    for side in SIDES:
        faces = hand[f"{side}_faces"]
        if faces is None and side not in hand_edges:
            raise InputError(f"no {side}_faces, and the checkpoint stores no hand topology", hands)
        edges[side] = mesh_edges(faces) if faces is not None else hand_edges[side]
    edges["object"] = mesh_edges(np.asarray(obj.faces))
    batch = {
        "image": torch.from_numpy(image_tensor(rgb, input_size))[None],
        "K": torch.from_numpy(rescale_intrinsics(K, size, square).astype(np.float32))[None],
        "box": torch.from_numpy(box224.astype(np.float32))[None],
        "obj_template": torch.from_numpy(template.astype(np.float32))[None],
        "edges": {m: torch.from_numpy(e) for m, e in edges.items()},
        "stats": batch_stats(stats, name, len(template)),
        "force_scale": dict(stats.force_scale),
        "meta": [(Path(image).stem, 0)],
        "object": name,
        "_rgb": rgb, "_K_orig": K, "_obj_faces": np.asarray(obj.faces),
    }
    for key in ("contact_freq", "contact_ratio", "force_typical", "rot_init", "force_mean"):
        batch[key] = batch["stats"][key]
    for side in SIDES:
        batch[f"{side}_verts"] = torch.from_numpy(hand[f"{side}_verts"].astype(np.float32))[None]
        batch[f"{side}_valid"] = torch.tensor([hand[f"{side}_valid"]])
    return batch


@torch.no_grad()
def refine_poses(model: torch.nn.Module, batch: dict, out: dict, masks: list[np.ndarray],
                 faces: np.ndarray, device: torch.device, cfg=None) -> tuple[dict, list]:
    """Fit each frame's last pose to its object mask and the predicted hand contacts
    (`learn.evaluate.pose_fit.fit_pose`), then run the network again with the force stage at the fits.

    Args:
      out: the network's output on `batch`.
      masks: per frame, the (S,S) bool visible-object mask at the model input size.
      faces: the object's (T,3) faces.
      cfg: `FitConfig` (default settings if None).

    Returns:
      (the second output, per frame a `FitResult` or None where the mask is empty and the
      network's pose is kept).
    """
    from egophi.learn.evaluate.pose_fit import FitConfig, fit_pose

    cfg = cfg or FitConfig()
    last = out["pose"][-1]
    fits, Rs, ts = [], [], []
    for b, mask in enumerate(masks):
        R = last["R"][b].float().cpu().numpy()
        t = last["t"][b].float().cpu().numpy()
        fit = None
        if mask.any():
            hands = [m for m in SIDES if bool(batch[f"{m}_valid"][b])]
            fit = fit_pose(batch["obj_template"][b].numpy(), faces, batch["K"][b].numpy(), mask,
                           [batch[f"{m}_verts"][b].numpy() for m in hands],
                           [out[m]["contact"][b].float().cpu().numpy() for m in hands],
                           R, last["verts"][b].float().cpu().numpy().mean(0), cfg)
            R, t = fit.R, fit.t
        fits.append(fit)
        Rs.append(R)
        ts.append(t)
    pose = (torch.from_numpy(np.stack(Rs)).float(), torch.from_numpy(np.stack(ts)).float())
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
        again = model(to_device(_model_batch(batch), device), force_pose=pose)
    return again, fits


@torch.no_grad()
def run_model(model: torch.nn.Module, batch: dict, device: torch.device,
              masks: list[np.ndarray] | None = None, fit_config=None,
              faces: np.ndarray | None = None, graphs=None) -> list[dict[str, np.ndarray]]:
    """The model's prediction of a batch, one dict per frame with the documented `.npz` keys.

    With `masks` (and the object's `faces`), the pose is refined by `refine_poses` and the
    per-vertex outputs are those of the force stage at the fitted pose. `graphs`: a
    `cuda_graph.GraphedForwards` of the model, to replay the forward from CUDA graphs.
    """
    model_batch = to_device(_model_batch(batch), device)
    if graphs is not None:
        out = graphs(model_batch)
    else:
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
            out = model(model_batch)
    fits = None
    if masks is not None:
        heads, fits = refine_poses(model, batch, out, masks, faces, device, fit_config)
        out = {**heads, "pose": out["pose"]}
    scale = batch["force_scale"]
    frames = []
    for b in range(len(batch["meta"])):
        pred = {}
        for m in MESHES:
            f = out[m]["force"][b].float().cpu().numpy()
            pred[CONTACT_KEY[m]] = out[m]["contact"][b].float().cpu().numpy()
            pred[f"{m}_force_normalized"] = f
            pred[FORCE_KEY[m]] = f * scale[m]
            pred[f"{m}_force_mag"] = out[m]["force_mag"][b].float().cpu().numpy() * scale[m]
        pose = out["pose"]
        pred["obj_rot"] = pose[-1]["R"][b].float().cpu().numpy()
        pred["obj_trans"] = pose[-1]["t"][b].float().cpu().numpy()
        pred["obj_verts"] = pose[-1]["verts"][b].float().cpu().numpy()
        pred["obj_rot_iters"] = np.stack([p["R"][b].float().cpu().numpy() for p in pose])
        pred["obj_trans_iters"] = np.stack([p["t"][b].float().cpu().numpy() for p in pose])
        if fits is not None:
            pred["pose_fitted"] = np.asarray(fits[b] is not None)
            if fits[b] is not None:
                pred["obj_rot"], pred["obj_trans"] = fits[b].R, fits[b].t
                pred["obj_verts"] = fits[b].verts
        for side in SIDES:
            pred[f"{side}_verts"] = batch[f"{side}_verts"][b].float().cpu().numpy()
            pred[f"{side}_valid"] = np.asarray(bool(batch[f"{side}_valid"][b]))
        pred["K"] = batch["K"][b].float().cpu().numpy()
        pred["box"] = batch["box"][b].float().cpu().numpy()
        pred["force_scale"] = np.array([scale[m] for m in MESHES], np.float64)
        frames.append(pred)
    return frames


def save_prediction(out_dir: str | os.PathLike, name: str, pred: dict[str, np.ndarray],
                    rgb: np.ndarray | None = None, picture: bool = True,
                    info: PictureInfo | None = None, gt: dict | None = None,
                    input_size: int = INPUT_SIZE) -> Path:
    """Write `NAME.npz` (and `NAME.png` when `picture` and an image are given); returns the npz path.

    Args:
      out_dir: output directory.
      name: file stem.
      pred: one frame of `run_model`.
      rgb: the input image (for the picture).
      picture: write the picture.
      info: title of the picture (default: NAME, no model named).
      gt: the frame's ground truth, drawn as a second row (see `pictures.render_prediction`).
      input_size: side of the model input that `pred`'s `K` and `box` refer to.
    """
    out_dir = Path(out_dir)
    path = out_dir / f"{name}.npz"
    save_npz(path, **{k: np.asarray(v) for k, v in pred.items()})
    if picture and rgb is not None:
        info = info or PictureInfo(name, None, "unnamed")
        render_prediction(out_dir / f"{name}.png", pred, rgb, info, gt=gt, input_size=input_size)
    return path


def _model_batch(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if not k.startswith("_")}


def predict_split(checkpoint: str | os.PathLike, data: str | os.PathLike, split: str,
                  out_dir: str | os.PathLike, *, batch_size: int = 8, device: str = "auto",
                  workers: int = 0, max_pictures: int = 16, fit_pose: bool = False,
                  fit_config=None, cuda_graph: bool = False) -> list[Path]:
    """Predict every frame of a dataset split; writes `SEQ_FRAME.npz`, and PNG pictures (model
    beside ground truth) of `max_pictures` frames spread over objects, sequences and frames.
    With `fit_pose`, each pose is refined against the dataset's object masks (`refine_poses`).
    With `cuda_graph` (CUDA only), the network's forward is replayed from CUDA graphs, one
    captured per object and batch shape (`learn.model.cuda_graph`).

    Returns:
      The written `.npz` paths, in dataset order.
    """
    from tqdm import tqdm

    from egophi.learn.data.dataset import EgoPHIDataset, make_loader
    from egophi.learn.train.checkpoint import load_checkpoint, model_from_checkpoint
    from egophi.learn.train.run_config import resolve_device

    dev = resolve_device(device)
    ckpt = load_checkpoint(checkpoint)
    model, stats, model_cfg = model_from_checkpoint(ckpt, dev)
    model_name = model_description(checkpoint, ckpt)
    ds = EgoPHIDataset(data, split, stats, input_size=model_cfg.image_size)
    picks = spread_picks(ds.index, ds.object_of, max_pictures)
    loader, _ = make_loader(ds, batch_size, shuffle=False, workers=workers, device=dev)
    graphs = None
    if cuda_graph and dev.type == "cuda":
        from egophi.learn.model.cuda_graph import GraphedForwards

        graphs = GraphedForwards(model, torch.bfloat16)
    paths = []
    for batch in tqdm(loader, desc=f"predict {split}", unit="batch", disable=None):
        masks = [ds.object_mask(s, f) for s, f in batch["meta"]] if fit_pose else None
        faces = ds.faces(batch["meta"][0][0])["object"]
        preds = run_model(model, batch, dev, masks=masks, fit_config=fit_config, faces=faces,
                          graphs=graphs)
        for b, ((seq, frame), pred) in enumerate(zip(batch["meta"], preds)):
            drawn = len(paths) in picks
            rgb = load_rgb(ds.layout.image(seq, frame)) if drawn else None
            gt = _ground_truth(batch, b) if drawn else None
            paths.append(save_prediction(out_dir, f"{seq}_{frame:05d}", pred, rgb,
                                         info=PictureInfo(seq, frame, model_name, split), gt=gt,
                                         input_size=model_cfg.image_size))
    return paths


def _ground_truth(batch: dict, b: int) -> dict[str, np.ndarray]:
    """Frame `b` of a batch's targets in picture units (contact 0/1, force magnitude in N)."""
    gt = {"obj_verts": batch["obj_verts"][b].float().cpu().numpy()}
    for m in MESHES:
        gt[CONTACT_KEY[m]] = batch[CONTACT_KEY[m]][b].float().cpu().numpy()
        gt[f"{m}_force_mag"] = (batch[f"{m}_force_mag"][b].float().cpu().numpy()
                                * float(batch["force_scale"][m]))
    return gt
