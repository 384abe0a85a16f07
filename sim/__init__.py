"""egophi.sim: MuJoCo/MJX label simulator for hand-object contact and force (EgoPHI).

The public API is re-exported here from the stage modules (see docs/INTERFACES.md). Imports are
lazy (PEP 562) so that `egophi-sim --help` and light users do not pay for JAX and MuJoCo.
"""

from __future__ import annotations

from egophi.sim.core.lazy_exports import lazy_exports

__version__ = "0.1.0"

# public name -> module under egophi.sim
_EXPORTS: dict[str, str] = {
    # errors and files
    "InputError": "core.errors",
    # rotations
    "axis_angle_to_matrix": "core.rotation",
    "matrix_to_axis_angle": "core.rotation",
    "axis_angle_to_matrix_jax": "core.rotation",
    "matrix_to_axis_angle_jax": "core.rotation",
    # hands
    "HandModel": "hands.model",
    "HandOutput": "hands.model",
    "load_mano": "hands.mano",
    "load_hand": "hands.load",
    "finger_curl_pose": "hands.builtin",
    # objects and sequences
    "ArticulatedObject": "objects.model",
    "load_object": "objects.load",
    "load_mesh_file": "objects.mesh_file",
    "zoo_names": "objects.zoo",
    "zoo_object": "objects.zoo",
    "surface_queries": "objects.zoo",
    "list_builtin_objects": "objects.load",
    "check_watertight": "objects.model",
    "Sequence": "formats.sequence",
    "read_sequence": "formats.sequence",
    "write_sequence": "formats.sequence",
    "validate_sequence": "formats.sequence",
    # datasets
    "DatasetInfo": "formats.dataset",
    "DatasetLayout": "formats.dataset",
    "read_dataset_info": "formats.dataset",
    "write_dataset_info": "formats.dataset",
    # physics kernels (label definition)
    "ContactParams": "physics.contact",
    "SurfaceQuery": "physics.surface_query",
    "PseudoNormals": "physics.surface_query",
    "closest_point_on_triangle": "physics.surface_query",
    "closest_point_on_triangle_jax": "physics.surface_query",
    "mesh_pseudonormals": "physics.surface_query",
    "reference_query": "physics.reference",
    "query_candidates": "physics.surface_query",
    "query_candidates_jax": "physics.surface_query",
    "penalty_forces": "physics.contact",
    "spread_reaction": "physics.contact",
    "object_contact_reference": "physics.contact",
    "reference_labels": "physics.contact",
    # build-scene
    "Scene": "scene.model",
    "build_scene": "scene.build",
    "load_scene": "scene.model",
    "load_or_build_scene": "scene.build",
    "SceneConfig": "scene.config",
    "scene_sign_rule": "scene.model",
    "analyze_object": "geometry.mesh_check",
    "ConvexPiece": "scene.convex_hull",
    "DecompositionSettings": "scene.decompose",
    "DecompositionQuality": "scene.hull_quality",
    "decompose_part": "scene.decompose",
    "decomposition_quality": "scene.hull_quality",
    # label
    "Labels": "formats.labels",
    "read_labels": "formats.labels",
    "write_labels": "formats.labels",
    "compute_labels": "label.compute",
    "label_frames_jax": "label.compute",
    "scene_arrays": "label.compute",
    "label_with_ray": "label.ray",
    # synth, rendering, pictures
    "SynthConfig": "synth.generate",
    "generate_sequence": "synth.generate",
    "synth_dataset": "synth.jobs",
    "FrameRenderer": "synth.render",
    "RenderStyle": "synth.render",
    "show_frame": "datasets.show",
    "show_dataset_frame": "datasets.show",
    "look_at": "core.camera",
    "project": "core.camera",
    "intrinsics": "core.camera",
    # real datasets
    "check_arctic": "datasets.doctor",
    "check_h2o": "datasets.doctor",
}

# Names of submodules (builtin_hand, convert_arctic, convert_h2o, ...) are never exported as
# functions here: `from egophi.sim import builtin_hand` must keep meaning the module.
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
