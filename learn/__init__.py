"""egophi.learn: the EgoPHI network (PyTorch): training, prediction and evaluation.

Public API re-exported lazily (PEP 562) from the stage modules, so that `egophi-learn --help`
does not import torch.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module under egophi.learn
_EXPORTS: dict[str, str] = {
    # configs and model
    "ModelConfig": "config",
    "LossConfig": "config",
    "model_config": "config",
    "loss_config": "config",
    "config_names": "config",
    "EgoPHI": "model.egophi",
    "build_model": "model.egophi",
    "BaselineEgoPHI": "model.baseline_loop",
    "GraphAttention": "model.graph",
    "NeighborTable": "model.graph",
    "build_neighbor_table": "model.graph",
    "InteractionBlock": "model.blocks",
    "ViTBackbone": "model.backbone",
    "rotation_6d_to_matrix": "rotation6d",
    "matrix_to_rotation_6d": "rotation6d",
    "geodesic_distance": "rotation6d",
    "compute_losses": "losses",
    # data
    "EgoPHIDataset": "data",
    "DatasetStats": "data",
    "compute_stats": "data",
    "ObjectBatchSampler": "data",
    "make_loader": "data",
    "rescale_intrinsics": "data",
    "mesh_edges": "data",
    # training, prediction, evaluation
    "TrainConfig": "run_config",
    "fit": "train",
    "load_checkpoint": "checkpoint",
    "model_from_checkpoint": "checkpoint",
    "predict_split": "predict",
    "evaluate_split": "evaluation",
    "run_model": "predict",
    "MetricAccumulator": "metrics",
    "contact_scores": "metrics",
    "dynamic_threshold": "metrics",
    "masked_errors": "metrics",
    "volumetric_iou": "metrics",
    "mpv_mm": "metrics",
    "constant_prediction": "baselines",
    "proximity_frame": "baselines",
    "write_synthetic_dataset": "testing",
    # distributed
    "DistInfo": "distributed",
    "ddp_setup": "distributed",
    "fit_ddp": "train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'egophi.learn' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"egophi.learn.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
