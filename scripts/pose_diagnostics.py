"""Issue 17 pose-stage diagnostics (the numbers of RESULTS.md, "Pose stage").

  python3 scripts/pose_diagnostics.py init DATA    # MPV of candidate starting poses per split
  python3 scripts/pose_diagnostics.py grads DATA [FIELD=VALUE ...]   # per-term gradient norms
  python3 scripts/pose_diagnostics.py floor DATA [STRIDE]   # MPV floor of unseen spins about z
  python3 scripts/pose_diagnostics.py fit CHECKPOINT DATA [STRIDE]   # where the fitted error is

`init`: MPV (mm) of the object posed at a starting rotation (identity, the train chordal mean,
the ground truth) and a starting centroid (the hands' mean centroid, the box-centre ray at the
mean depth of the hand vertices inside the box as `ModelConfig.box_anchor`, that plus the train
median offset along the ray, the ground truth), on every 4th train frame and every 8th
test / OOD frame. `grads`: the L2 norm of each weighted loss term's gradient at the pose head
(decoder + rotation / translation outputs), the pose blocks and the backbone of an untrained
`small` model (overrides as `--set` of fit), averaged over 3 train batches of 4.
`floor`: per object, the turns about its z axis (synth's uniform yaw) that leave the template
within 3 mm of itself (`learn.model.symmetry.spin_floor_mm`), the MPV they cost an estimator that
cannot see them, and the frame-mean of that floor over the test and OOD frames that
`evaluate --stride STRIDE` scores (default 4 / 8 as in RESULTS.md: test 4, ood 8).
`fit`: on the test frames (every STRIDE-th, default 4), the network's last pose and the
test-time fit (`learn.evaluate.pose_fit`) from it: MPV, MPV-S, centroid error and its depth part; the
fit's error split into rotation (fitted rotation at the true centroid, MPV-S) and centroid
(true rotation at the fitted centroid, MPV); and the fit started at the *true* pose, whose
drift is the error the fit's energy itself allows (its floor), with both energies.
"""

from __future__ import annotations

import sys

import numpy as np


def _frames(root: str, split: str, step: int) -> list[dict]:
    from egophi.learn.data.dataset import EgoPHIDataset

    ds = EgoPHIDataset(root, split)
    out = []
    for i in range(0, len(ds), step):
        s = ds[i]
        gt = s["obj_template"] @ s["obj_rot"].T + s["obj_trans"]
        hands = [s[f"{m}_verts"] for m in ("left", "right") if s[f"{m}_valid"]]
        anchor = np.mean([h.mean(0) for h in hands], 0)
        box, K = s["box"], s["K"]
        ray = np.linalg.solve(K, [(box[0] + box[2]) / 2 - 0.5, (box[1] + box[3]) / 2 - 0.5, 1.0])
        pts = np.concatenate(hands)
        uv = pts @ K.T
        uv = uv[:, :2] / uv[:, 2:] + 0.5
        inside = (uv >= box[:2]).all(1) & (uv < box[2:]).all(1)
        z = pts[inside, 2].mean() if inside.any() else anchor[2]
        T = s["obj_template"]
        radius = np.linalg.norm(T - T.mean(0), axis=1).max()
        half = 0.5 * np.hypot(box[2] - box[0], box[3] - box[1])  # box half-diagonal, px
        out.append({"T": T, "R": s["obj_rot"], "gt": gt, "hands": anchor,
                    "ray": ray / ray[2] * z, "dir": ray / np.linalg.norm(ray),
                    "unit_ray": ray / ray[2], "size_depth": K[0, 0] * radius / max(half, 1e-6)})
    return out


def _mpv(f: dict, R: np.ndarray, centre: np.ndarray) -> float:
    T = f["T"]
    return float(np.linalg.norm((T - T.mean(0)) @ R.T + centre - f["gt"], axis=1).mean() * 1000)


def init_table(root: str) -> None:
    """Print the MPV of each candidate start on train, test and OOD."""
    from egophi.learn.data.data_stats import chordal_mean

    train = _frames(root, "train", 4)
    R_mean = chordal_mean(np.stack([f["R"] for f in train]))
    dz = float(np.median([(f["gt"].mean(0) - f["ray"]) @ f["dir"] for f in train]))
    print(f"train median centroid offset behind the box-ray point: {dz * 1000:.0f} mm")
    # depth from the box size: z = c f r / (box half-diagonal), c the train median ratio
    c_ratio = float(np.median([f["gt"].mean(0)[2] / f["size_depth"] for f in train]))
    print(f"train median depth / (f r / box half-diagonal): {c_ratio:.3f}")
    for split in ("train", "test", "ood"):
        frames = train if split == "train" else _frames(root, split, 8)
        rows = {}
        for f in frames:
            c = f["gt"].mean(0)
            cand = {"I @ hands": (np.eye(3), f["hands"]), "mean R @ hands": (R_mean, f["hands"]),
                    "I @ box ray": (np.eye(3), f["ray"]), "mean R @ box ray": (R_mean, f["ray"]),
                    "mean R @ box ray + offset": (R_mean, f["ray"] + dz * f["dir"]),
                    "mean R @ box-size depth": (R_mean, f["unit_ray"] * c_ratio * f["size_depth"]),
                    "GT R @ box ray": (f["R"], f["ray"]), "mean R @ GT centroid": (R_mean, c)}
            for k, (R, centre) in cand.items():
                rows.setdefault(k, []).append(_mpv(f, R, centre))
        print(f"{split} ({len(frames)} frames): "
              + " | ".join(f"{k} {np.mean(v):.0f}" for k, v in rows.items()))


def grad_table(root: str, overrides: list[str]) -> None:
    """Print per-term gradient norms at the pose head, pose blocks and backbone."""
    import torch

    from egophi.learn.data.data_stats import compute_stats
    from egophi.learn.data.dataset import EgoPHIDataset, make_loader
    from egophi.learn.model.config import loss_config, model_config
    from egophi.learn.model.egophi import build_model
    from egophi.learn.model.losses import compute_losses
    from egophi.learn.train.fit import parse_overrides

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model_changes, _ = parse_overrides(",".join(overrides)) if overrides else ({}, {})
    stats = compute_stats(root)
    loader, _ = make_loader(EgoPHIDataset(root, "train", stats, input_size=128), 4, shuffle=True)
    model, cfg = build_model(model_config("small", **model_changes)), loss_config("small")
    groups = {"pose head": [p for n, p in model.named_parameters()
                            if n.split(".")[0] in ("pose_decoder", "head_rot", "head_trans")],
              "pose blocks": list(model.pose_blocks.parameters()),
              "backbone": list(model.backbone.parameters())}
    weights = ("w_contact", "w_force_mag", "w_force_dir", "w_verts", "w_rot", "w_trans")
    norms: dict = {}
    batches = iter(loader)
    for _ in range(3):
        batch = next(batches)
        for w in weights:
            only = {k: (getattr(cfg, k) if k == w else 0.0) for k in weights}
            total, _ = compute_losses(model(batch), batch, cfg.replace(**only))
            model.zero_grad()
            total.backward()
            for g, params in groups.items():
                sq = sum(float(p.grad.norm() ** 2) for p in params if p.grad is not None)
                norms.setdefault((w, g), []).append(sq ** 0.5)
    for w in weights:
        print(f"{w:12s}" + "  ".join(f"{g} {np.mean(norms[(w, g)]):.3g}" for g in groups))


def floor_table(root: str, stride: int | None) -> None:
    """Print the spin floor of every object and its frame-mean over test and OOD."""
    from egophi.learn.data.dataset import EgoPHIDataset
    from egophi.learn.model.symmetry import spin_floor_mm

    floors: dict[str, tuple[float, int]] = {}
    for split, default in (("test", 4), ("ood", 8)):
        ds = EgoPHIDataset(root, split, stride=stride or default)
        per_frame = []
        for i in range(len(ds)):
            name = str(ds.object_of[i])
            if name not in floors:
                s = ds[i]
                floors[name] = spin_floor_mm(s["obj_template"])
                mm, n = floors[name]
                print(f"{name:12s} {n:4d} of 720 half-degree turns alike   floor {mm:5.1f} mm")
            per_frame.append(floors[name][0])
        print(f"{split}: {len(per_frame)} frames, frame-mean floor {np.mean(per_frame):.1f} mm")


def fit_table(checkpoint: str, root: str, stride: int | None) -> None:
    """Print per-frame and mean pose errors of the network and of the test-time fit."""
    import torch

    from egophi.learn.data.dataset import EgoPHIDataset, make_loader, to_device
    from egophi.learn.evaluate.pose_fit import fit_pose
    from egophi.learn.evaluate.predict import _model_batch
    from egophi.learn.model.symmetry import mpv_sym_mm, symmetry_rotations
    from egophi.learn.train.checkpoint import load_checkpoint, model_from_checkpoint

    dev = torch.device("cpu")
    model, stats, cfg = model_from_checkpoint(load_checkpoint(checkpoint), dev)
    ds = EgoPHIDataset(root, "test", stats, input_size=cfg.image_size, stride=stride or 4)
    loader, _ = make_loader(ds, 8, shuffle=False, workers=0, device=dev)
    rows, syms = [], {}
    for batch in loader:
        with torch.no_grad():
            out = model(to_device(_model_batch(batch), dev))
        name = batch["object"]
        syms.setdefault(name, symmetry_rotations(batch["obj_template"][0].numpy()))
        faces = ds.faces(batch["meta"][0][0])["object"]
        for b, (seq, frame) in enumerate(batch["meta"]):
            f64 = {k: batch[k][b].numpy().astype(np.float64) for k in ("obj_template", "obj_rot", "obj_trans")}
            T, R, t = f64["obj_template"], f64["obj_rot"], f64["obj_trans"]
            gt = T @ R.T + t
            gc = gt.mean(0)

            def mpv_s(V, T=T, R=R, t=t, S=syms[name]):
                return float(mpv_sym_mm(V[None], R[None], t[None], T, S)[0])

            mask = ds.object_mask(seq, frame)
            if not mask.any():
                continue
            sides = [m for m in ("left", "right") if bool(batch[f"{m}_valid"][b])]
            hands = [batch[f"{m}_verts"][b].numpy() for m in sides]
            probs = [out[m]["contact"][b].float().numpy() for m in sides]
            V0 = out["pose"][-1]["verts"][b].float().numpy().astype(np.float64)
            R0 = out["pose"][-1]["R"][b].float().numpy().astype(np.float64)
            fit = fit_pose(T, faces, batch["K"][b].numpy(), mask, hands, probs, R0, V0.mean(0))
            from_gt = fit_pose(T, faces, batch["K"][b].numpy(), mask, hands, probs, R, gc)
            c1 = fit.verts.mean(0)
            rows.append({
                "net MPV": _mpv_of(V0, gt), "net MPV-S": mpv_s(V0),
                "net c err": 1000 * np.linalg.norm(V0.mean(0) - gc),
                "net z err": 1000 * abs(V0.mean(0)[2] - gc[2]),
                "fit MPV": _mpv_of(fit.verts, gt), "fit MPV-S": mpv_s(fit.verts),
                "fit c err": 1000 * np.linalg.norm(c1 - gc), "fit z err": 1000 * abs(c1[2] - gc[2]),
                "fit rot-only MPV-S": mpv_s(fit.verts - c1 + gc),
                "fit centroid-only MPV": _mpv_of(gt - gc + c1, gt),
                "fit from truth MPV-S": mpv_s(from_gt.verts),
                "E fit": fit.energy["total"], "E truth start": from_gt.energy["total"]})
            print(name, " ".join(f"{k}={v:.1f}" for k, v in rows[-1].items()), flush=True)
    print(f"mean over {len(rows)} test frames (mm; energies unitless):")
    for k in rows[0]:
        print(f"  {k:24s} {np.mean([r[k] for r in rows]):7.1f}")


def _mpv_of(V: np.ndarray, gt: np.ndarray) -> float:
    return float(1000 * np.linalg.norm(V - gt, axis=1).mean())


if __name__ == "__main__":
    if len(sys.argv) < 3 or sys.argv[1] not in ("init", "grads", "floor", "fit"):
        sys.exit(__doc__)
    if sys.argv[1] == "fit":
        fit_table(sys.argv[2], sys.argv[3], int(sys.argv[4]) if len(sys.argv) > 4 else None)
    elif sys.argv[1] == "init":
        init_table(sys.argv[2])
    elif sys.argv[1] == "floor":
        floor_table(sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else None)
    else:
        grad_table(sys.argv[2], sys.argv[3:])
