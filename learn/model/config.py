"""Configuration of the EgoPHI network and its training losses.

Named presets (`model_config(name)`, `loss_config(name)`):

- `tiny`: a depth-2, 64-wide ViT and one block per stage, for CPU tests and smoke runs.
- `small`: the CPU recipe of RESULTS.md (issue 17): a depth-2, 64-wide ViT at 128 px, d = 32,
  one pose and one force block, 3 pose iterations, and the loss/output changes that make it
  learn at this scale (calibrated contact BCE, contact and force priors, in-contact force loss,
  a pose start from the train mean rotation on the box-centre ray, a larger pose-head init).
- `paper`: the paper's "Implementation" section: ViT-B/16, d = 512, 4 heads, 4 pose blocks,
  4 force blocks, 3 pose iterations (paper Sec. 4; reference code eth-siplab/EgoPHI).

The loss weights of `paper` follow the reference training script's scalings, re-expressed for
our normalized units (see `LossConfig`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of `EgoPHI` (see `egophi.learn.model.egophi`)."""

    backbone: str = "vit_base_patch16_224"
    """timm model name of the ViT backbone (patch grid `image_size / patch`)."""

    backbone_weights: str | None = None
    """Local `.pth` / `.safetensors` / `.npz` weights for the backbone; None = random init.
    Nothing is ever downloaded."""

    backbone_depth: int | None = None
    """Override of the ViT depth (number of transformer layers); None = the timm default."""

    backbone_embed_dim: int | None = None
    """Override of the ViT width C; None = the timm default (768 for ViT-B)."""

    backbone_num_heads: int | None = None
    """Override of the ViT head count; None = the timm default."""

    image_size: int = 224
    """Side of the square input image in pixels; `K` and `box` are in these pixels."""

    d_model: int = 512
    """Width d of the vertex features in the interaction blocks."""

    num_heads: int = 4
    """Attention heads of the GAT and of the cross-attention."""

    num_pose_blocks: int = 4
    """Interaction blocks in the pose stage (run once per pose iteration)."""

    num_force_blocks: int = 4
    """Interaction blocks in the force stage (separate weights)."""

    num_pose_iterations: int = 3
    """Iterations N of the iterative refinement module (IRM)."""

    use_irm: bool = True
    """False = the "without IRM" ablation: one single-shot pose prediction from R = I, t = 0."""

    ffn_ratio: int = 4
    """Hidden width of the block FFN as a multiple of d."""

    gat_negative_slope: float = 0.2
    """LeakyReLU slope of the GAT attention logits (as in GAT / PyG `GATConv`)."""

    activation_checkpointing: bool = False
    """Recompute each interaction block in backward instead of keeping its activations
    (torch.utils.checkpoint; ~1/3 more block compute, activation memory ~ block inputs only)."""

    selective_recompute: bool = False
    """Recompute only the cheap, wide activations of each block in backward: the FFN's GELU and
    the GAT's per-head neighbour aggregate (`(V, H, d)`, the projection's input); every matmul
    output is kept, so no matmul runs twice (selective activation checkpointing). Saves about a
    quarter of the blocks' saved activations; outputs and gradients are unchanged."""

    scene_scale_m: float = 0.2
    """Length (m) that camera-frame coordinates are divided by after centring on the hands'
    anchor, so that geometry inputs and translation updates have unit magnitude."""

    default_depth_m: float = 0.5
    """Depth (m) of the pose anchor on the box-centre ray when neither hand is valid."""

    rot_prior: bool = False
    """Start the pose refinement from the train split's mean camera-frame object rotation
    (`batch["rot_init"]`, `DatasetStats.rot_mean`) instead of R = I. In a camera frame with y
    down, an upright object is ~180 deg from the identity (155 deg on average on the synthetic
    benchmark; 88 deg from the mean)."""

    box_anchor: bool = False
    """Put the pose anchor on the ray through the object box centre, at the mean depth of the
    valid hand vertices that project into the box (the hands' mean depth when none does),
    instead of at the hands' mean centroid. On the synthetic benchmark the anchor moves from
    112 mm to 85 mm from the object centroid, most of the rest being depth."""

    pose_head_init_std: float = 1e-3
    """Standard deviation of the initial rotation / translation output weights (biases start at
    the identity increment). The pose losses reach the decoder input, the pose blocks and the
    backbone through these weights, so their gradient there scales with this value: at 1e-3
    it is ~1 % of the force terms' (measured on the small config)."""

    force_proximity: bool = False
    """Force stage: also embed, per object vertex, the offset to the nearest valid hand vertex
    and, per hand vertex, the offset to the nearest object vertex under the predicted pose
    (squashed as `r / (2 cm + |r|)`): the proximity baseline's cue, given to the network (not
    in the paper)."""

    contact_prior: bool = False
    """Add the train split's per-vertex contact log-odds (`batch["contact_freq"]`) to the contact
    logits, so that an untrained head predicts the constant baseline and learns a residual
    (the prior-probability bias initialisation of focal-loss detectors, per vertex)."""

    force_prior: bool = False
    """Predict the force magnitude as `typical * exp(head)` with `typical` the train split's mean
    in-contact magnitude of the mesh (`batch["force_typical"]`), instead of `sigmoid(head)` in
    units of the dataset maximum (which starts far from the targets and saturates)."""

    object_force_prior: str = "mesh"
    """With `force_prior`, the object's `typical`: "mesh" (one in-contact mean per object) or
    "vertex" (the train per-vertex mean magnitude `batch["force_mean"]["object"]`, i.e. the
    constant baseline's force, floored at 0.1 x the mesh value), so that an untrained head
    predicts the constant baseline's object force and learns a residual."""

    @property
    def pose_iterations(self) -> int:
        """Iterations actually run: `num_pose_iterations`, or 1 without the IRM."""
        return self.num_pose_iterations if self.use_irm else 1

    def replace(self, **changes) -> ModelConfig:
        """A copy with `changes` applied (unknown names raise TypeError)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class LossConfig:
    """Weights and constants of `egophi.learn.model.losses.compute_losses` (paper Sec. 3.6)."""

    w_contact: float = 1.0
    """lambda_c: weight of the whole contact loss (BCE + VCB + regularization + smoothness)."""

    w_vcb: float = 0.8
    """Weight of the vertex-level class-balanced (VCB) loss inside the contact loss."""

    w_contact_reg: float = 0.8
    """Weight of the dataset-level contact regularization inside the contact loss."""

    w_smooth: float = 1.0
    """Weight of the edge smoothness of predicted contact inside the contact loss."""

    w_force_mag: float = 1.0
    """lambda_m: weight of the contact-weighted L2 magnitude loss (+ its regularizer)."""

    w_force_mag_reg: float = 0.5
    """Weight of the mean-magnitude regularizer inside the magnitude loss."""

    w_force_dir: float = 0.25
    """lambda_v: weight of the contact-weighted direction loss."""

    w_verts: float = 1.0
    """lambda_p: weight of the posed-object vertex loss."""

    w_rot: float = 0.7
    """lambda_r: weight of the geodesic rotation loss (radians)."""

    w_trans: float = 1.0
    """lambda_t: weight of the translation loss."""

    contact_weight: float = 10.0
    """Multiplier of the magnitude error on ground-truth contact vertices (others weigh 1)."""

    vcb_beta: float = 0.9999
    """beta of the class-balanced effective number (1 - beta^n) / (1 - beta)."""

    vcb_samples: float = 1000.0
    """Pseudo sample count that per-vertex contact frequencies are scaled to in VCB."""

    vcb_vertex_blend: float = 0.3
    """Share of the per-vertex frequency (vs. the global one) in the VCB class counts."""

    vcb_min_samples: float = 20.0
    """Floor of a class's pseudo count in VCB (keeps weights of never-seen classes finite)."""

    vcb_fp_weight: float = 0.5
    """Weight of VCB's penalty on the mean probability of ground-truth non-contact vertices."""

    length_scale_m: float = 0.1
    """Pose errors (vertices, translation) are measured in units of this length (m)."""

    iteration_weights: tuple[float, ...] | None = None
    """Per-iteration weights of the pose losses; None = (i + 1) / N as in the reference."""

    contact_bce: str = "balanced"
    """Contact BCE: "balanced" (batch class-balanced weights N / (2 N_pos), N / (2 N_neg): an
    implied positive weight of N_neg / N_pos, tens on hands), "plain" (calibrated BCE with
    `pos_weight`) or "focal" (focal loss with `focal_gamma`, positives weighted `pos_weight`)."""

    pos_weight: float = 1.0
    """Positive-class weight of the "plain" and "focal" contact BCE."""

    focal_gamma: float = 2.0
    """Focusing exponent gamma of the "focal" contact BCE."""

    force_loss: str = "mse"
    """Magnitude loss: "mse" (the reference's contact-weighted L2 over all vertices, normalized
    units) or "log_l1" (L1 of log magnitudes on ground-truth contact vertices only, where the
    metrics score it, zero-force vertices skipped; its minimizer is the conditional median of
    the positive magnitudes) or "rel_l1" (L1 on all ground-truth contact vertices, the masked
    MAE's own objective, divided by the batch's mean target there)."""

    def replace(self, **changes) -> LossConfig:
        """A copy with `changes` applied (unknown names raise TypeError)."""
        return dataclasses.replace(self, **changes)


_MODEL_CONFIGS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    "tiny": ModelConfig(
        backbone="vit_tiny_patch16_224",
        backbone_depth=2,
        backbone_embed_dim=64,
        backbone_num_heads=2,
        d_model=64,
        num_heads=2,
        num_pose_blocks=1,
        num_force_blocks=1,
        num_pose_iterations=2,
    ),
}

# `tiny`'s backbone and block counts at 128 px, narrower vertex features, 3 IRM iterations.
_MODEL_CONFIGS["small"] = _MODEL_CONFIGS["tiny"].replace(
    image_size=128, d_model=32, num_pose_iterations=3, contact_prior=True, force_prior=True,
    rot_prior=True, box_anchor=True, pose_head_init_std=0.03, object_force_prior="vertex")

_LOSS_CONFIGS: dict[str, LossConfig] = {
    "paper": LossConfig(),
    "tiny": LossConfig(),
    # Calibrated contact (the hand metric thresholds probabilities at 0.3, so the balanced BCE's
    # implied positive weight of ~50 marks contact almost everywhere); VCB and the dataset
    # regularizer pull towards the prior the model already starts from, so they are off.
    "small": LossConfig(contact_bce="plain", pos_weight=2.0, w_vcb=0.0, w_contact_reg=0.0,
                        w_smooth=0.1, force_loss="rel_l1", w_force_mag_reg=0.0),
}


def config_names() -> tuple[str, ...]:
    """Names of the presets."""
    return tuple(_MODEL_CONFIGS)


def model_config(name: str, **changes) -> ModelConfig:
    """The named `ModelConfig` preset, with optional field `changes`.

    Raises:
      ValueError: unknown preset name.
    """
    if name not in _MODEL_CONFIGS:
        raise ValueError(f"unknown model config {name!r}; choose from {config_names()}")
    return _MODEL_CONFIGS[name].replace(**changes)


def loss_config(name: str = "paper", **changes) -> LossConfig:
    """The named `LossConfig` preset, with optional field `changes`.

    Raises:
      ValueError: unknown preset name.
    """
    if name not in _LOSS_CONFIGS:
        raise ValueError(f"unknown loss config {name!r}; choose from {tuple(_LOSS_CONFIGS)}")
    return _LOSS_CONFIGS[name].replace(**changes)
