"""Checkpoint files of a training run: writing, reading, and the model they hold.

A checkpoint is a `torch.save`d dict; `learn.train.fit` documents its keys. It is written
atomically (`save_checkpoint`), so a crash never leaves a truncated file.
"""

from __future__ import annotations

import dataclasses
import random
from pathlib import Path

import numpy as np

from egophi.learn.train.run_config import build_model
from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import atomic_path

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"


def rng_state() -> dict:
    """The torch, numpy, python (and CUDA) RNG states of this process."""
    import torch

    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore the RNG states of `rng_state`."""
    import torch

    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path, state: dict) -> None:
    """Write a checkpoint atomically (a crash never leaves a truncated file)."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read a checkpoint; `InputError` if it is missing or not one of ours."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # pickle/zip errors of a foreign or damaged file
        raise InputError(f"not a readable checkpoint ({type(e).__name__})", path) from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "stats" not in ckpt:
        raise InputError("not an egophi-learn checkpoint (no model/stats)", path)
    return ckpt


def model_from_checkpoint(ckpt: dict, device):
    """(model in eval mode, DatasetStats, ModelConfig) of a checkpoint."""
    from egophi.learn.data.dataset import DatasetStats
    from egophi.learn.model.config import ModelConfig

    model_cfg = ModelConfig(**ckpt["model_config"])
    # Backbone weights are in the state dict; do not require the original file.
    if getattr(model_cfg, "backbone_weights", None) is not None:
        model_cfg = dataclasses.replace(model_cfg, backbone_weights=None)
    model = build_model(ckpt["config"]["model_builder"], model_cfg).to(device)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, DatasetStats.from_json(ckpt["stats"]), model_cfg


