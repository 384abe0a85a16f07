# ruff: noqa: F722  (jaxtyping shape strings such as "B V 3" are not forward references)
"""Training objective of EgoPHI (paper Sec. 3.6; reference code eth-siplab/EgoPHI `train.py`,
contact terms after HACO, Jung et al. 2025).

    L = w_contact (BCE + w_vcb VCB + w_contact_reg REG + w_smooth SMOOTH)
      + w_force_mag (MAG + w_force_mag_reg MAG_REG) + w_force_dir DIR
      + w_verts VERTS + w_rot ROT + w_trans TRANS

Each contact / force term is summed over the three meshes; samples whose hand is invalid
(`*_valid` False) contribute nothing to that hand's terms. Per mesh, with p = sigmoid(logit),
c the 0/1 target, over valid samples:

- BCE (`contact_bce`): "balanced" binary cross-entropy with batch class-balanced weights
  `N / (2 N_pos)`, `N / (2 N_neg)` (the reference); "plain" BCE with `pos_weight` on positives
  (calibrated probabilities); "focal" `(1 - p_t)^gamma` BCE with `pos_weight`.
- VCB: BCE weighted per vertex by class-balanced weights `(1 - beta) / (1 - beta^n_vc)` from the
  per-vertex train contact frequency `contact_freq[m]` (blended with the global frequency,
  floored and normalized as in HACO), plus `vcb_fp_weight * mean((1 - c) p)`. Without stats
  the batch's contact frequency stands in for the dataset's.
- REG (dataset-level contact regularization): `mean |p - contact_freq[m]|` per vertex; with
  only `contact_ratio[m]` the per-sample `|mean_v p - ratio|`; 0 without stats.
- SMOOTH: mean over mesh edges of `(p_i - p_j)^2` (a graph-Laplacian form of HACO's
  smoothness: it penalizes isolated contact vertices).
- MAG (`force_loss`): "mse" `mean(w (m_pred - m_gt)^2)`, `w = contact_weight` on target
  contact, else 1; "log_l1" `mean |log m_pred - log m_gt|` over target contact vertices with
  force (scale-free; minimized by the conditional median); "rel_l1" `mean |m_pred - m_gt|`
  over all target contact vertices, zero-force ones included (the metric's mask), divided by
  the batch's mean target magnitude there (scale-free; minimized by the median the masked
  MAE rewards; 29 % of in-contact object vertices of the synthetic benchmark carry no force).
- MAG_REG: `|mean_v(p m_pred) - mean_v(m_gt)|` per sample: the mean gated magnitude per mesh.
- DIR: `sum c |u_pred - u_gt|^2 / sum c`: direction error on target contact vertices.

Pose, per iteration i with weight w_i (default (i + 1) / N, normalized to sum 1), lengths in
units of `length_scale_m`: VERTS mean squared vertex distance, ROT geodesic angle (rad),
TRANS squared distance of the object centroid `t + R mean(template)` (independent of where the
template's origin lies). The unweighted terms of each iteration are also returned, as
`pose_verts_it{i}`, `pose_rot_it{i}`, `pose_trans_it{i}` (for the curves; not in the total).

A batch padded to a shape bucket (`learn.data.buckets.pad_batch`) carries `sample_valid` (B,),
`obj_vertex_valid` (B, VO) and `edge_valid` {mesh: (E,)}: padded samples, object vertices and
edges get zero weight in every term and every mean (means over vertices are over the real
ones), so each term equals the unpadded batch's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from egophi.learn.model.config import LossConfig
from egophi.learn.model.rotation6d import geodesic_distance
from egophi.sim.formats.label_schema import key_of

MESHES: tuple[str, ...] = ("left", "right", "object")
TERMS: tuple[str, ...] = ("contact_bce", "contact_vcb", "contact_reg", "contact_smooth",
                          "force_mag", "force_mag_reg", "force_dir",
                          "pose_verts", "pose_rot", "pose_trans")


def _masked_mean(x: Tensor, weight: Tensor) -> Tensor:
    """`sum(x * weight) / sum(weight)` (0 when the weight is all zero)."""
    weight = weight.expand_as(x).to(x.dtype)
    return (x * weight).sum() / weight.sum().clamp_min(1.0)


def _vertex_mean(x: Float[Tensor, "B V"], weight: Tensor) -> Float[Tensor, "B 1"]:
    """Per-sample mean over the vertices of weight > 0 (`weight` (B, V); (B, 1): all)."""
    if weight.shape[1] == 1:
        return x.mean(dim=1, keepdim=True)
    w = (weight > 0).to(x.dtype)
    return (x * w).sum(dim=1, keepdim=True) / w.sum(dim=1, keepdim=True).clamp_min(1.0)


def weighted_bce(logit: Float[Tensor, "B V"], target: Float[Tensor, "B V"],
                 valid: Float[Tensor, "B 1"]) -> Tensor:
    """Batch class-balanced BCE over the valid samples (see module docstring)."""
    n = (valid.expand_as(target)).sum()
    pos = (target * valid).sum()
    w_pos = n / (2.0 * pos.clamp_min(1.0))
    w_neg = n / (2.0 * (n - pos).clamp_min(1.0))
    weight = torch.where(target > 0.5, w_pos, w_neg) * valid
    bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    return (weight * bce).sum() / n.clamp_min(1.0)


def contact_bce(logit: Float[Tensor, "B V"], target: Float[Tensor, "B V"],
                valid: Float[Tensor, "B 1"], cfg: LossConfig) -> Tensor:
    """The contact BCE selected by `cfg.contact_bce` (see the module docstring)."""
    if cfg.contact_bce == "balanced":
        return weighted_bce(logit, target, valid)
    if cfg.contact_bce not in ("plain", "focal"):
        raise ValueError(f"unknown contact_bce {cfg.contact_bce!r} (balanced, plain or focal)")
    bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    weight = torch.where(target > 0.5, cfg.pos_weight, 1.0)
    if cfg.contact_bce == "focal":
        p = torch.sigmoid(logit)
        p_t = torch.where(target > 0.5, p, 1.0 - p)
        weight = weight * (1.0 - p_t).pow(cfg.focal_gamma)
    return _masked_mean(weight * bce, valid)


def magnitude_loss(mag: Float[Tensor, "B V"], mag_gt: Float[Tensor, "B V"],
                   target: Float[Tensor, "B V"], valid: Float[Tensor, "B 1"],
                   cfg: LossConfig) -> Tensor:
    """The force-magnitude loss selected by `cfg.force_loss` (see the module docstring)."""
    if cfg.force_loss == "mse":
        weight = torch.where(target > 0.5, cfg.contact_weight, 1.0)
        return _masked_mean(weight * (mag - mag_gt) ** 2, valid)
    if cfg.force_loss == "rel_l1":
        mask = (target > 0.5).float() * valid
        norm = _masked_mean(mag_gt, mask).detach().clamp_min(1e-6)
        return _masked_mean((mag - mag_gt).abs(), mask) / norm
    if cfg.force_loss != "log_l1":
        raise ValueError(f"unknown force_loss {cfg.force_loss!r} (mse, log_l1 or rel_l1)")
    mask = (target > 0.5) & (mag_gt > 0)
    err = (mag.clamp_min(1e-8).log() - mag_gt.clamp_min(1e-8).log()).abs()
    return _masked_mean(torch.where(mask, err, 0.0), mask.float() * valid)


def vcb_class_weights(freq: Float[Tensor, " V"], cfg: LossConfig,
                      vertex_valid: Tensor | None = None) -> Float[Tensor, "V 2"]:
    """Per-vertex class-balanced weights `[w_no_contact, w_contact]`, each row summing to 1.

    Args:
      freq: `(V,)` fraction of training frames in which each vertex is in contact.
      cfg: `vcb_*` constants.
      vertex_valid: optional `(V,)` real vertices (the global frequency is their mean).
    """
    freq = freq.float().clamp(0.0, 1.0)
    per_vertex = torch.stack([1.0 - freq, freq], dim=-1) * cfg.vcb_samples
    if vertex_valid is None:
        g = freq.mean()
    else:
        w = vertex_valid.to(freq.dtype)
        g = (freq * w).sum() / w.sum().clamp_min(1.0)
    overall = torch.stack([1.0 - g, g]) * cfg.vcb_samples
    counts = cfg.vcb_vertex_blend * per_vertex + (1.0 - cfg.vcb_vertex_blend) * overall
    counts = counts.clamp_min(cfg.vcb_min_samples)
    counts = counts / counts.sum(dim=-1, keepdim=True) * cfg.vcb_samples
    # A Python float base, not a device tensor made from one: no host-to-device copy, so a
    # CUDA graph can capture the loss.
    beta = float(cfg.vcb_beta)
    effective = 1.0 - torch.pow(beta, counts.double())
    weights = ((1.0 - beta) / effective).float()
    return weights / weights.sum(dim=-1, keepdim=True)


def vcb_loss(logit: Float[Tensor, "B V"], target: Float[Tensor, "B V"],
             valid: Float[Tensor, "B 1"], freq: Float[Tensor, " V"] | None,
             cfg: LossConfig, vertex_valid: Tensor | None = None) -> Tensor:
    """Vertex-level class-balanced BCE plus the false-positive penalty (HACO); `valid` may be
    per vertex `(B, V)`, `vertex_valid` `(V,)` marks the real vertices of a padded batch."""
    if freq is None:
        # Batch frequency as a stand-in for the dataset's (no gradient flows through it).
        freq = (target * valid).sum(0) / valid.sum(0).clamp_min(1.0)
    w = vcb_class_weights(freq.to(logit.device), cfg, vertex_valid)     # (V, 2)
    weight = torch.where(target > 0.5, w[:, 1], w[:, 0])
    bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    prob = torch.sigmoid(logit)
    return (_masked_mean(bce * weight, valid)
            + cfg.vcb_fp_weight * _masked_mean((1.0 - target) * prob, valid))


def contact_regularization(prob: Float[Tensor, "B V"], valid: Float[Tensor, "B 1"],
                           freq: Tensor | None, ratio: float | Tensor | None) -> Tensor:
    """Dataset-level prior on predicted contact (see module docstring); `valid` (B, 1) or per
    vertex (B, V)."""
    if freq is not None:
        return _masked_mean((prob - freq.to(prob)[None]).abs(), valid)
    if ratio is not None:
        if isinstance(ratio, Tensor):
            ratio = ratio.to(prob)
        return _masked_mean((_vertex_mean(prob, valid) - ratio).abs(),
                            valid.amax(dim=1, keepdim=True))
    return prob.new_zeros(())


def edge_smoothness(prob: Float[Tensor, "B V"], edges: Tensor, valid: Float[Tensor, "B 1"],
                    edge_valid: Tensor | None = None) -> Tensor:
    """Mean squared contact-probability difference across mesh edges (the real ones,
    `edge_valid` (E,), of a padded batch)."""
    if edges.numel() == 0:
        return prob.new_zeros(())
    edges = edges.to(prob.device).long()
    diff = prob[:, edges[0]] - prob[:, edges[1]]
    if edge_valid is not None:
        valid = valid * edge_valid.to(device=prob.device, dtype=valid.dtype)[None]
    return _masked_mean(diff.square(), valid)


def _iteration_weights(n: int, cfg: LossConfig, device) -> Tensor:
    if cfg.iteration_weights is None:
        w = torch.arange(1, n + 1, dtype=torch.float32, device=device)
    else:
        if len(cfg.iteration_weights) != n:
            raise ValueError(f"LossConfig.iteration_weights has {len(cfg.iteration_weights)} "
                             f"entries for {n} pose iterations")
        w = torch.tensor(cfg.iteration_weights, dtype=torch.float32, device=device)
    return w / w.sum()


def _required(batch: dict, keys: list[str]) -> None:
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(f"batch lacks the targets {missing}")


def _pose_terms(poses: list[dict], batch: dict, cfg: LossConfig, terms: dict,
                sample: Tensor | None, obj_vertex: Tensor | None) -> dict[str, Tensor]:
    """Add the iteration-weighted pose terms to `terms`; return the per-iteration ones.

    `sample` (B,) and `obj_vertex` (B, VO) weigh a padded batch's samples and vertices."""
    device = poses[0]["R"].device
    w_iter = _iteration_weights(len(poses), cfg, device)
    R_gt = batch["obj_rot"].to(device).float()
    t_gt = batch["obj_trans"].to(device).float()
    verts_gt = batch["obj_verts"].to(device).float()
    template = batch["obj_template"].to(device).float()
    if obj_vertex is None:
        c_T = template.mean(dim=1)
    else:
        w_v = obj_vertex.float()[..., None]
        c_T = (template * w_v).sum(dim=1) / w_v.sum(dim=1).clamp_min(1.0)
    centre_gt = t_gt + (R_gt @ c_T[..., None])[..., 0]
    scale = cfg.length_scale_m
    per_iteration = {}

    def sample_mean(x: Tensor, per_vertex: Tensor | None = None) -> Tensor:
        """Mean over the real samples (and vertices) of a padded batch, else the plain mean."""
        if sample is None and per_vertex is None:
            return x.mean()
        w = torch.ones_like(x) if sample is None else sample.view(-1, *[1] * (x.ndim - 1))
        return _masked_mean(x, w if per_vertex is None else w * per_vertex)

    vertex_weight = None if obj_vertex is None else obj_vertex.float()
    for i, (w, pose) in enumerate(zip(w_iter, poses)):
        verts_err = sample_mean(((pose["verts"].float() - verts_gt) / scale).square().sum(-1),
                                vertex_weight)
        centre = pose["t"].float() + (pose["R"].float() @ c_T[..., None])[..., 0]
        trans_err = sample_mean(((centre - centre_gt) / scale).square().sum(-1))
        rot_err = sample_mean(geodesic_distance(pose["R"].float(), R_gt))
        terms["pose_verts"] = terms["pose_verts"] + w * verts_err
        terms["pose_trans"] = terms["pose_trans"] + w * trans_err
        terms["pose_rot"] = terms["pose_rot"] + w * rot_err
        per_iteration.update({f"pose_verts_it{i}": verts_err, f"pose_rot_it{i}": rot_err,
                              f"pose_trans_it{i}": trans_err})
    return per_iteration


def compute_losses(out: dict, batch: dict, cfg: LossConfig) -> tuple[Tensor, dict[str, Tensor]]:
    """Total training loss and its named terms.

    Args:
      out: `EgoPHI.forward` output.
      batch: the batch with targets (`obj_rot`, `obj_trans`, `obj_verts`,
        `{m}_contact`, `{m}_force_mag`, `{m}_force_dir`; optional `contact_freq`,
        `contact_ratio`).
      cfg: weights and constants.

    Returns:
      `(total, terms)`: `total` a scalar with gradient; `terms` maps each name in `TERMS`
      (unweighted, summed over meshes), the per-iteration pose terms and `total` to detached
      scalars.

    Raises:
      ValueError: a target is missing, `iteration_weights` does not fit, or an unknown
        `contact_bce` / `force_loss`.
    """
    _required(batch, ["obj_rot", "obj_trans", "obj_verts", "obj_template", "edges"]
              + [f"{m}_{k}" for m in MESHES for k in ("contact", "force_mag", "force_dir")])
    device = out["object"]["contact_logit"].device
    ones = torch.ones(out["object"]["contact_logit"].shape[0], device=device, dtype=torch.bool)
    freqs = batch.get("contact_freq") or {}
    ratios = batch.get("contact_ratio") or {}
    terms = {k: torch.zeros((), device=device) for k in TERMS}
    sample = batch.get("sample_valid")              # padded batches (learn.data.buckets)
    sample = None if sample is None else sample.to(device=device, dtype=torch.float32)
    obj_vertex = batch.get("obj_vertex_valid")
    obj_vertex = None if obj_vertex is None else obj_vertex.to(device=device, dtype=torch.bool)
    edge_valid = batch.get("edge_valid") or {}
    for m in MESHES:
        pred = out[m]
        valid = batch.get(f"{m}_valid", ones) if m != "object" else ones
        valid = valid.to(device=device, dtype=torch.float32)[:, None]     # (B, 1)
        if sample is not None:
            valid = valid * sample[:, None]
        per_vertex = None
        if m == "object" and obj_vertex is not None:
            per_vertex = obj_vertex[0]
            weight = valid * obj_vertex.float()                            # (B, V)
        else:
            weight = valid
        target = batch[key_of(m, "contact")].to(device).float()
        logit = pred["contact_logit"].float()
        prob = torch.sigmoid(logit)
        freq = freqs.get(m)
        terms["contact_bce"] = terms["contact_bce"] + contact_bce(logit, target, weight, cfg)
        terms["contact_vcb"] = terms["contact_vcb"] + vcb_loss(logit, target, weight, freq, cfg,
                                                               per_vertex)
        terms["contact_reg"] = terms["contact_reg"] + contact_regularization(
            prob, weight, freq, ratios.get(m))
        terms["contact_smooth"] = terms["contact_smooth"] + edge_smoothness(
            prob, batch["edges"][m], valid, edge_valid.get(m))

        mag_gt = batch[f"{m}_force_mag"].to(device).float()
        mag = pred["force_mag"].float()
        terms["force_mag"] = terms["force_mag"] + magnitude_loss(mag, mag_gt, target, weight,
                                                                 cfg)
        mean_gap = (_vertex_mean(prob * mag, weight) - _vertex_mean(mag_gt, weight)).abs()
        terms["force_mag_reg"] = terms["force_mag_reg"] + _masked_mean(mean_gap, valid)
        dir_gt = batch[f"{m}_force_dir"].to(device).float()
        err = (pred["force_dir"].float() - dir_gt).square().sum(dim=-1)
        terms["force_dir"] = terms["force_dir"] + _masked_mean(err, target * weight)

    per_iteration = _pose_terms(out["pose"], batch, cfg, terms, sample, obj_vertex)
    total = (cfg.w_contact * (terms["contact_bce"] + cfg.w_vcb * terms["contact_vcb"]
                              + cfg.w_contact_reg * terms["contact_reg"]
                              + cfg.w_smooth * terms["contact_smooth"])
             + cfg.w_force_mag * (terms["force_mag"] + cfg.w_force_mag_reg * terms["force_mag_reg"])
             + cfg.w_force_dir * terms["force_dir"]
             + cfg.w_verts * terms["pose_verts"] + cfg.w_rot * terms["pose_rot"]
             + cfg.w_trans * terms["pose_trans"])
    named = {k: v.detach() for k, v in {**terms, **per_iteration}.items()}
    named["total"] = total.detach()
    return total, named
