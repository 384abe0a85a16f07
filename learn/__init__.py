"""egophi.learn: the EgoPHI network (PyTorch): training, prediction and evaluation.

Public API re-exported lazily (PEP 562) from the stage modules, so that `egophi-learn --help`
does not import torch.
"""

from __future__ import annotations

from egophi.sim.core.lazy_exports import lazy_exports

__version__ = "0.1.0"

# submodule under egophi.learn -> the public names it provides
_MODULES: dict[str, tuple[str, ...]] = {
    "model.config": ("ModelConfig", "LossConfig", "model_config", "loss_config", "config_names"),
    "model.egophi": ("EgoPHI", "build_model"),
    "model.baseline_loop": ("BaselineEgoPHI",),
    "model.graph": ("GraphAttention", "NeighborTable", "build_neighbor_table"),
    "model.blocks": ("InteractionBlock",),
    "model.backbone": ("ViTBackbone",),
    "model.rotation6d": ("rotation_6d_to_matrix", "matrix_to_rotation_6d", "geodesic_distance"),
    "model.losses": ("compute_losses",),
    "data.dataset": (
        "EgoPHIDataset", "DatasetStats", "compute_stats", "ObjectBatchSampler", "make_loader",
        "rescale_intrinsics", "mesh_edges",
    ),
    "train.run_config": ("TrainConfig",),
    "train.fit": ("fit", "fit_ddp"),
    "train.checkpoint": ("load_checkpoint", "model_from_checkpoint"),
    "evaluate.predict": ("predict_split", "run_model"),
    "evaluate.evaluation": ("evaluate_split",),
    "model.metrics": (
        "MetricAccumulator", "contact_scores", "dynamic_threshold", "masked_errors",
        "volumetric_iou", "mpv_mm",
    ),
    "evaluate.baselines": ("constant_prediction", "proximity_frame"),
    "testing": ("write_synthetic_dataset",),
    "train.distributed": ("DistInfo", "ddp_setup"),
}
_EXPORTS = {name: mod for mod, names in _MODULES.items() for name in names}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
