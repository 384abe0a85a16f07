"""The root configuration of a training run and what it resolves to.

`TrainConfig` is what `egophi-learn fit` parses (its options are generated from the fields and
their docstrings, `field_help`) and what `RUN/config.json` and every checkpoint store.
`build_configs` resolves it to the network's `ModelConfig` and the `LossConfig`; `build_model`
and `import_object` turn the run's import paths into objects.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import textwrap
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from egophi.sim.core.errors import InputError


@dataclass(frozen=True)
class TrainConfig:
    """Root configuration of a training run (one field per CLI option of `egophi-learn fit`)."""

    data: str
    """Dataset directory in the learning layout (dataset.json with a "train" split)."""

    out: str
    """Run directory: config.json, checkpoint.pt, best.pt and tb/ are written there."""

    config: str = "tiny"
    """Named model/loss preset of egophi.learn.model.config ("tiny" or "paper")."""

    epochs: int = 10
    """Number of passes over the train split."""

    batch: int = 8
    """Frames per batch (a batch holds one object); under --ddp the batch of one process."""

    lr: float = 1e-4
    """AdamW learning rate."""

    weight_decay: float = 1e-4
    """AdamW weight decay (decoupled)."""

    grad_clip: float = 1.0
    """Maximum global gradient norm; 0 disables clipping."""

    schedule: str = "constant"
    """Learning-rate schedule over the run: "constant" or "cosine" (to 0 at the end). The run's
    progress is steps / (max_steps or epochs x batches), or elapsed / max_seconds if larger; a
    resume with a longer horizon decays over the new one (a cosine rate rises to that point)."""

    warmup_steps: int = 0
    """Linear learning-rate warmup from lr / warmup_steps over this many first steps."""

    max_seconds: float = 0.0
    """Stop (and checkpoint, resumable) after this many seconds of training wall time (summed
    over resumes); 0 = no limit."""

    val_every: int = 0
    """Validate (and keep best.pt) every this many steps as well as after each epoch; 0 = after
    each epoch only."""

    val_stride: int = 1
    """Validate on every this-many-th frame of each val sequence (cheaper validation)."""

    seed: int = 0
    """Seed of the model initialization, the batch order and every RNG."""

    device: str = "auto"
    """"auto" (CUDA when present), "cpu" or "cuda"; CUDA trains under bf16 autocast."""

    resume: bool = False
    """Continue from RUN/checkpoint.pt (same losses as an uninterrupted run)."""

    early_stop: int = 0
    """Stop after this many epochs without a lower validation loss; 0 = never."""

    workers: int = 0
    """DataLoader worker processes."""

    compile: bool = False
    """torch.compile each training step's forward and losses as one graph without breaks
    (`learn.model.compile.compile_step`); the first step of each new batch shape compiles."""

    bucket: int = 256
    """With --compile: pad each training batch's object vertices to a multiple of N (and its
    neighbour table, edges and short last batches to match; masked, so the losses do not
    change: learn.data.buckets), so objects of one bucket share one compiled graph; 0 = no
    padding (one compilation per object and batch size). Eager steps are never padded."""

    max_steps: int = 0
    """Stop (and checkpoint) after this many optimizer steps in total; 0 = no limit."""

    balanced_sampling: bool = False
    """Balanced contact sampling: frames with and without hand contact drawn equally often."""

    augment_roll: float = 0.0
    """Camera-roll augmentation of the train split: each sample is seen by the camera rolled
    about its optical axis by a uniform angle in [-DEG, DEG] (image resampled, hands, pose and
    forces rotated; learn.data.augment); 0 = off."""

    log_every: int = 10
    """Write train losses to TensorBoard every this many steps."""

    threads: int = 0
    """CPU threads of torch (torch.set_num_threads); 0 = torch's default. On a shared CPU, 1
    thread per run is several times faster than oversubscribed default threads."""

    model: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Changes of the preset's ModelConfig fields, e.g. {"use_irm": False} (the paper's "w/o
    IRM" ablation) or {"backbone_weights": "vit.pth"}; the network's settings live in ModelConfig
    alone."""

    loss: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Changes of the preset's LossConfig fields, e.g. {"contact_bce": "focal"}."""

    model_builder: str = "egophi.learn.model.egophi:build_model"
    """Import path `module:function` of the model builder, called with the ModelConfig."""

    loss_fn: str = "egophi.learn.model.losses:compute_losses"
    """Import path of `compute_losses(out, batch, loss_cfg) -> (total, terms)`."""


# default import paths of runs written before egophi.learn's stage packages -> the current ones
FORMER_PATHS = {
    "egophi.learn.losses:compute_losses":  # learn_move: keep
        "egophi.learn.model.losses:compute_losses",
}


def train_config_from_dict(raw: Mapping[str, Any]) -> TrainConfig:
    """A `TrainConfig` from its `dataclasses.asdict` form (config.json, checkpoints).

    Runs written before the model and loss changes were nested carry flat `irm`,
    `backbone_weights` and `overrides` ("FIELD=VALUE,...") entries; they map to the same
    ModelConfig / LossConfig changes as then. Unknown keys (e.g. "ddp") are ignored. Import paths
    of modules that have since moved (`FORMER_PATHS`) are read as their new ones.
    """
    raw = dict(raw)
    for key in ("model_builder", "loss_fn"):
        if raw.get(key) in FORMER_PATHS:
            raw[key] = FORMER_PATHS[raw[key]]
    model, loss = dict(raw.pop("model", None) or {}), dict(raw.pop("loss", None) or {})
    if {"irm", "backbone_weights", "overrides"} & raw.keys():
        model_changes, loss_changes = parse_overrides(raw.pop("overrides", "") or "")
        model.update({"use_irm": bool(raw.pop("irm", True)), **model_changes})
        weights = raw.pop("backbone_weights", None)
        if weights is not None:  # the flag won over an override of the same field
            model["backbone_weights"] = weights
        loss.update(loss_changes)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in raw.items() if k in known}, model=model, loss=loss)


def field_help(cls) -> dict[str, str]:
    """Field name -> its attribute docstring (the string literal under the field) of a dataclass."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            out[node.target.id] = " ".join(str(nxt.value.value).split())
    return out



def import_object(path: str):
    """`module:name` -> the named object."""
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise InputError(f"cannot import {path!r} ({e})") from None


def resolve_device(name: str):
    """"auto" | "cpu" | "cuda" -> a torch device; `InputError` for CUDA without a GPU."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda, but no CUDA device is available")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise InputError(f"unknown device {name!r} (auto, cpu or cuda)")
    return torch.device(name)


def parse_overrides(text: str) -> tuple[dict, dict]:
    """`"a=1,b=x"` -> (ModelConfig changes, LossConfig changes), values typed like the fields.

    Raises:
      InputError: an unknown field or a value of the wrong type.
    """
    from egophi.learn.model.config import LossConfig, ModelConfig

    out: tuple[dict, dict] = ({}, {})
    fields = [{f.name: f for f in dataclasses.fields(cls)} for cls in (ModelConfig, LossConfig)]
    for item in filter(None, (x.strip() for x in text.split(","))):
        name, eq, raw = item.partition("=")
        name = name.strip()
        which = next((i for i, known in enumerate(fields) if name in known), None)
        if which is None or not eq:
            raise InputError(f"override {item!r} is not FIELD=VALUE of a ModelConfig or "
                             "LossConfig field")
        out[which][name] = _typed(raw.strip(), fields[which][name].default, name)
    return out


def _typed(raw: str, default, name: str):
    if raw.lower() in ("none", "null"):
        return None
    try:
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return raw.lower() in ("true", "1")
        if isinstance(default, int):
            return int(raw)
        if isinstance(default, float):
            return float(raw)
    except ValueError:
        raise InputError(f"override {name}={raw!r} is not a {type(default).__name__}") from None
    return raw


def build_configs(config: TrainConfig):
    """(ModelConfig, LossConfig) of a run: the named preset with the run's `model` / `loss`
    changes.

    Raises:
      InputError: an unknown preset, or a change of a field the config does not have.
    """
    from egophi.learn.model.config import LossConfig, ModelConfig, loss_config, model_config

    for name, cls in (("model", ModelConfig), ("loss", LossConfig)):
        unknown = sorted(set(getattr(config, name)) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise InputError(f"TrainConfig.{name}: {unknown} are not {cls.__name__} fields")
    try:
        return (model_config(config.config, **config.model),
                loss_config(config.config, **config.loss))
    except ValueError as e:
        raise InputError(str(e)) from None


def build_model(builder: str, model_cfg):
    """The model of a run from its builder path and ModelConfig."""
    return import_object(builder)(model_cfg)

