"""egophi.sim: MuJoCo/MJX label simulator for hand-object contact and force (EgoPHI).

The public API is re-exported here from the stage modules (see docs/INTERFACES.md). Imports are
lazy (PEP 562) so that `egophi-sim --help` and light users do not pay for JAX and MuJoCo.
"""

from __future__ import annotations

from egophi.sim.lazy_exports import lazy_exports

__version__ = "0.1.0"

# public name -> module under egophi.sim
_EXPORTS: dict[str, str] = {
    # errors and files
    "InputError": "errors",
    # rotations
    "axis_angle_to_matrix": "rotation",
    "matrix_to_axis_angle": "rotation",
    "axis_angle_to_matrix_jax": "rotation",
    "matrix_to_axis_angle_jax": "rotation",
    # hands
    "HandModel": "hands",
    "HandOutput": "hands",
    "load_mano": "hands",
    "load_hand": "hands",
    "finger_curl_pose": "builtin_hand",
    # objects and sequences
    "ArticulatedObject": "object_model",
    "load_object": "objects",
    "load_mesh_file": "mesh_file",
    "zoo_names": "mesh_zoo",
    "zoo_object": "mesh_zoo",
    "surface_queries": "mesh_zoo",
    "list_builtin_objects": "objects",
    "check_watertight": "object_model",
    "Sequence": "sequence",
    "read_sequence": "sequence",
    "write_sequence": "sequence",
    "validate_sequence": "sequence",
    # datasets
    "DatasetInfo": "dataset",
    "DatasetLayout": "dataset",
    "read_dataset_info": "dataset",
    "write_dataset_info": "dataset",
    # physics kernels (label definition)
    "ContactParams": "contact",
    "SurfaceQuery": "contact",
    "PseudoNormals": "contact",
    "closest_point_on_triangle": "contact",
    "closest_point_on_triangle_jax": "contact",
    "mesh_pseudonormals": "contact",
    "reference_query": "contact",
    "query_candidates": "contact",
    "query_candidates_jax": "contact",
    "penalty_forces": "contact",
    "spread_reaction": "contact",
    "object_contact_reference": "contact",
    "reference_labels": "contact",
    # build-scene
    "Scene": "scene",
    "build_scene": "scene",
    "load_scene": "scene",
    "load_or_build_scene": "scene",
    "SceneConfig": "scene_config",
    "scene_sign_rule": "scene_model",
    "analyze_object": "mesh_check",
    "ConvexPiece": "convex_hull",
    "DecompositionSettings": "decompose",
    "DecompositionQuality": "hull_quality",
    "decompose_part": "decompose",
    "decomposition_quality": "hull_quality",
    # label
    "Labels": "labels",
    "read_labels": "labels",
    "write_labels": "labels",
    "compute_labels": "labels",
    "label_frames_jax": "labels",
    "scene_arrays": "labels",
    "label_with_ray": "shard",
    # synth, rendering, pictures
    "SynthConfig": "synth",
    "generate_sequence": "synth",
    "synth_dataset": "synth_jobs",
    "FrameRenderer": "render",
    "RenderStyle": "render",
    "show_frame": "show",
    "show_dataset_frame": "show",
    "look_at": "camera",
    "project": "camera",
    "intrinsics": "camera",
    # real datasets
    "check_arctic": "doctor",
    "check_h2o": "doctor",
}

# Names of submodules (builtin_hand, convert_arctic, convert_h2o, ...) are never exported as
# functions here: `from egophi.sim import builtin_hand` must keep meaning the module.
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
