"""Hand model container and MANO-layout linear blend skinning (numpy and JAX).

Mirrors smplx's ``MANO`` (smplx/body_models.py) and ``lbs`` (smplx/lbs.py):

* shape: ``v_shaped = v_template + Σ_l betas_l shapedirs[:, :, l]`` (``blend_shapes``);
* joints: ``J = J_regressor @ v_shaped`` (``vertices2joints``);
* pose: ``full_pose = [global_orient, hand_pose] + pose_mean``, where with PCA
  ``hand_pose = einsum('bi,ij->bj', coeffs, hands_components[:num_pca_comps])`` and
  ``pose_mean = [0, 0, 0, hands_mean]`` (zeros if ``flat_hand_mean``). As in smplx, asking for
  45 PCA components turns PCA off (the 45 values are then the axis-angle pose itself);
* pose blend shapes: ``v_posed = v_shaped + Σ_p ((R_j - I) flattened)_p posedirs[:, :, p]`` over
  the 15 non-root joints;
* skinning: relative rotations chained down ``parents``; each vertex moves with
  ``Σ_j weights[v, j] G_j (x - J_j)`` (``batch_rigid_transform``);
* output joints: the 16 skeleton joints, then 5 fingertip vertices in smplx's
  ``vertex_ids['mano']`` order (thumb, index, middle, ring, pinky), then ``+ transl``.

The only deliberate difference is the exact Rodrigues map (see `egophi.sim.core.rotation`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from egophi.sim.core.rotation import axis_angle_to_matrix, axis_angle_to_matrix_jax
from egophi.sim.formats.sequence import SIDES

NUM_JOINTS = 16
NUM_HAND_POSE = 45
# MANO's kinematic tree: 0 wrist; 1-3 index; 4-6 middle; 7-9 pinky; 10-12 ring; 13-15 thumb.
MANO_PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], dtype=np.int64)
# smplx `vertex_ids['mano']`, in the order smplx appends them to the 16 joints.
MANO_TIP_VERTEX_IDS = np.array([744, 320, 443, 554, 671], dtype=np.int64)
TIP_NAMES = ("thumb", "index", "middle", "ring", "pinky")
# Last joint of each finger chain, in the order of TIP_NAMES.
TIP_PARENT_JOINTS = np.array([15, 3, 6, 12, 9], dtype=np.int64)


class HandOutput(NamedTuple):
    """Posed hand, metres.

    Fields:
      vertices: (B, V, 3) posed vertices.
      joints:   (B, 21, 3) 16 skeleton joints, then thumb/index/middle/ring/pinky tips.
    """

    vertices: np.ndarray
    joints: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class HandModel:
    """A hand in MANO's layout; the same `forward` serves MANO files and the built-in hand.

    Fields (V vertices, S shape directions, P pose-blend directions, T faces):
      name:             str, e.g. "mano:/path/MANO_RIGHT.pkl" or "builtin".
      side:             "right" | "left".
      v_template:       (V, 3) float64 rest vertices, metres.
      shapedirs:        (V, 3, S) float64 shape blend shapes (MANO layout; S = 10 for MANO).
      posedirs:         (V, 3, P) float64 pose blend shapes in MANO's *file* layout, P = 135
                        (15 joints × 9 entries of R - I, row-major) or P = 0 for none. smplx keeps
                        the same numbers as ``reshape(V*3, P).T``.
      J_regressor:      (16, V) float64 dense joint regressor.
      weights:          (V, 16) float64 skinning weights, rows sum to 1.
      parents:          (16,) int64 parent joint, -1 for the root; parents[i] < i.
      faces:            (T, 3) int64 triangles, outward (counter-clockwise seen from outside).
      hands_components: (K, 45) float64 pose PCA basis, one component per row (K = 45 for MANO).
      hands_mean:       (45,) float64 mean hand pose (axis-angle), added unless flat_hand_mean.
      tip_vertex_ids:   (5,) int64 fingertip vertices: thumb, index, middle, ring, pinky.
      use_pca:          hand_pose holds PCA coefficients (ignored when num_pca_comps == 45).
      num_pca_comps:    number of PCA coefficients when use_pca.
      flat_hand_mean:   if True the zero pose is the flat template, else hands_mean.
    """

    name: str
    side: str
    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray
    tip_vertex_ids: np.ndarray
    use_pca: bool = False
    num_pca_comps: int = 45
    flat_hand_mean: bool = False

    def __post_init__(self):
        for key, value in _check_arrays(self).items():
            # Read-only copies: the container is frozen, so are its arrays.
            value.flags.writeable = False
            object.__setattr__(self, key, value)

    # ------------------------------------------------------------------ derived quantities
    @property
    def num_verts(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def pca_active(self) -> bool:
        """Whether hand_pose is read as PCA coefficients (smplx: never for 45 components)."""
        return bool(self.use_pca) and self.num_pca_comps != NUM_HAND_POSE

    @property
    def hand_pose_dim(self) -> int:
        return self.num_pca_comps if self.pca_active else NUM_HAND_POSE

    @property
    def pose_mean(self) -> np.ndarray:
        """(48,) mean full pose: zeros for the global orientation, then hands_mean or zeros."""
        mean = np.zeros(NUM_HAND_POSE) if self.flat_hand_mean else self.hands_mean
        return np.concatenate([np.zeros(3), mean])

    def replace(self, **changes) -> HandModel:
        """A copy with some fields changed (e.g. ``model.replace(use_pca=True)``)."""
        return dataclasses.replace(self, **changes)

    def rest_joints(self, betas: np.ndarray | None = None) -> np.ndarray:
        """(16, 3) skeleton joints of the shaped, unposed template (float64)."""
        v = self.v_template
        if betas is not None:
            betas = np.asarray(betas, dtype=np.float64).reshape(-1)
            v = v + self.shapedirs[:, :, : betas.shape[0]] @ betas
        return self.J_regressor @ v

    # ------------------------------------------------------------------------- skinning
    def full_pose(self, global_orient, hand_pose, xp=np):
        """(B, 48) axis-angle pose (PCA expanded, mean added) from the forward inputs."""
        if self.pca_active:
            comps = xp.asarray(self.hands_components[: self.num_pca_comps], dtype=hand_pose.dtype)
            hand_pose = xp.einsum("bi,ij->bj", hand_pose, comps)
        pose = xp.concatenate([global_orient, hand_pose], axis=1)
        return pose + xp.asarray(self.pose_mean, dtype=pose.dtype)

    def _inputs(self, global_orient, hand_pose, betas, transl, dtype, xp):
        hand_pose = xp.asarray(hand_pose, dtype=dtype)
        if hand_pose.ndim != 2 or hand_pose.shape[1] != self.hand_pose_dim:
            raise ValueError(
                f"hand_pose must be (B, {self.hand_pose_dim}), got {tuple(hand_pose.shape)}"
            )
        batch = hand_pose.shape[0]
        if global_orient is None:
            global_orient = xp.zeros((batch, 3), dtype)
        global_orient = xp.asarray(global_orient, dtype)
        if tuple(global_orient.shape) != (batch, 3):
            got = tuple(global_orient.shape)
            raise ValueError(f"global_orient must be ({batch}, 3), got {got}")
        if betas is None:
            betas = xp.zeros((batch, self.num_betas), dtype)
        betas = xp.asarray(betas, dtype)
        if betas.ndim != 2 or betas.shape[0] != batch or betas.shape[1] > self.num_betas:
            raise ValueError(
                f"betas must be ({batch}, <= {self.num_betas}), got {tuple(betas.shape)}"
            )
        if transl is not None:
            transl = xp.asarray(transl, dtype)
            if tuple(transl.shape) != (batch, 3):
                raise ValueError(f"transl must be ({batch}, 3), got {tuple(transl.shape)}")
        return global_orient, hand_pose, betas, transl

    def forward(self, global_orient, hand_pose, betas=None, transl=None, dtype=np.float64):
        """Pose the hand (numpy).

        Args:
          global_orient: (B, 3) root axis-angle (rotation about the wrist joint), or None for 0.
          hand_pose: (B, 45) axis-angle of joints 1..15 relative to their parents, or
            (B, num_pca_comps) PCA coefficients when `pca_active`.
          betas: (B, L) shape coefficients, L <= num_betas (missing ones are 0), or None.
          transl: (B, 3) translation in metres added last, or None.
          dtype: np.float64 or np.float32; the whole computation runs in it.

        Returns:
          HandOutput with vertices (B, V, 3) and joints (B, 21, 3), metres.

        Raises:
          ValueError: on inputs of the wrong shape.
        """
        dtype = np.dtype(dtype)
        go, hp, betas, transl = self._inputs(global_orient, hand_pose, betas, transl, dtype, np)
        arrays = self._arrays(dtype.name, "numpy")
        verts, joints = lbs(betas, self.full_pose(go, hp), *arrays, self.parents)
        return _finish(verts, joints, self.tip_vertex_ids, transl, np)

    def forward_jax(self, global_orient, hand_pose, betas=None, transl=None, dtype="float32"):
        """Pose the hand (JAX; jit-able, differentiable). Same maths and arguments as `forward`.

        Returns:
          HandOutput of jax arrays.
        """
        import jax.numpy as jnp

        dtype = np.dtype(dtype)
        go, hp, betas, transl = self._inputs(global_orient, hand_pose, betas, transl, dtype, jnp)
        # numpy constants: jnp ops embed them; converting them here inside a jit trace (and
        # caching the result) would leak tracers into later calls.
        arrays = self._arrays(dtype.name, "numpy")
        verts, joints = lbs_jax(betas, self.full_pose(go, hp, xp=jnp), *arrays, self.parents)
        return _finish(verts, joints, self.tip_vertex_ids, transl, jnp)

    @functools.lru_cache(maxsize=8)  # noqa: B019 - models are few and long-lived
    def _arrays(self, dtype: str, backend: str):
        names = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights")
        return tuple(np.ascontiguousarray(getattr(self, n), dtype=dtype) for n in names)


def _finish(verts, joints, tip_ids, transl, xp):
    joints = xp.concatenate([joints, verts[:, tip_ids]], axis=1)
    if transl is not None:
        verts = verts + transl[:, None, :]
        joints = joints + transl[:, None, :]
    return HandOutput(verts, joints)


# ------------------------------------------------------------------------------ kernels


def lbs(betas, full_pose, v_template, shapedirs, posedirs, J_regressor, weights, parents):
    """MANO/SMPL linear blend skinning in numpy (smplx ``lbs`` with ``pose2rot=True``).

    Args:
      betas: (B, L) shape coefficients, L <= S.
      full_pose: (B, J*3) axis-angle of all joints (root first).
      v_template: (V, 3).
      shapedirs: (V, 3, S).
      posedirs: (V, 3, (J-1)*9) or (V, 3, 0).
      J_regressor: (J, V).
      weights: (V, J).
      parents: (J,) int, parents[i] < i.

    Returns:
      (vertices (B, V, 3), joints (B, J, 3)), in the dtype of `v_template`.
    """
    batch, num_verts = full_pose.shape[0], v_template.shape[0]
    # Flattened matmuls instead of einsum: same sums, far faster in numpy.
    num_betas = betas.shape[1]
    sd = shapedirs[:, :, :num_betas].reshape(num_verts * 3, num_betas)
    v_shaped = v_template + (betas @ sd.T).reshape(batch, num_verts, 3)
    joints = J_regressor @ v_shaped  # (J, V) @ (B, V, 3) -> (B, J, 3)
    rot = axis_angle_to_matrix(full_pose.reshape(batch, -1, 3))
    v_posed = v_shaped
    if posedirs.shape[2]:
        feat = (rot[:, 1:] - np.eye(3, dtype=rot.dtype)).reshape(batch, -1)
        pd = posedirs.reshape(num_verts * 3, posedirs.shape[2])
        v_posed = v_shaped + (feat @ pd.T).reshape(batch, num_verts, 3)
    world_rot, world_t = _chain(rot, joints, parents, np)
    # Skinning transform of joint j: x ↦ G_j (x - J_j) = R_j x + (t_j - R_j J_j).
    offset = world_t - (world_rot @ joints[..., None])[..., 0]
    num_joints = world_rot.shape[1]
    blend_r = (weights @ world_rot.reshape(batch, num_joints, 9)).reshape(batch, num_verts, 3, 3)
    blend_t = weights @ offset
    verts = np.sum(blend_r * v_posed[:, :, None, :], axis=-1) + blend_t
    return verts, world_t


def lbs_jax(betas, full_pose, v_template, shapedirs, posedirs, J_regressor, weights, parents):
    """JAX twin of `lbs` (same arguments; `parents` must be a host numpy array)."""
    import jax.numpy as jnp

    batch = full_pose.shape[0]
    v_shaped = v_template + jnp.einsum("bl,vcl->bvc", betas, shapedirs[:, :, : betas.shape[1]])
    joints = jnp.einsum("jv,bvc->bjc", J_regressor, v_shaped)
    rot = axis_angle_to_matrix_jax(full_pose.reshape(batch, -1, 3))
    v_posed = v_shaped
    if posedirs.shape[2]:
        feat = (rot[:, 1:] - jnp.eye(3, dtype=rot.dtype)).reshape(batch, -1)
        v_posed = v_shaped + jnp.einsum("bp,vcp->bvc", feat, posedirs)
    world_rot, world_t = _chain(rot, joints, parents, jnp)
    offset = world_t - jnp.einsum("bjmn,bjn->bjm", world_rot, joints)
    blend_r = jnp.einsum("vj,bjmn->bvmn", weights, world_rot)
    blend_t = jnp.einsum("vj,bjm->bvm", weights, offset)
    verts = jnp.einsum("bvmn,bvn->bvm", blend_r, v_posed) + blend_t
    return verts, world_t


def _chain(rot, joints, parents, xp):
    """World rotations (B, J, 3, 3) and joint positions (B, J, 3) down the kinematic tree."""
    parents = np.asarray(parents)
    world_r = [rot[:, 0]]
    world_t = [joints[:, 0]]
    for i in range(1, len(parents)):
        p = int(parents[i])
        rel = joints[:, i] - joints[:, p]
        world_r.append(world_r[p] @ rot[:, i])
        world_t.append(world_t[p] + xp.einsum("bmn,bn->bm", world_r[p], rel))
    return xp.stack(world_r, axis=1), xp.stack(world_t, axis=1)


# --------------------------------------------------------------------------- validation


def _check_arrays(m: HandModel) -> dict[str, np.ndarray]:
    """Validate shapes and values of a HandModel; returns normalized arrays (ValueError)."""
    if m.side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {m.side!r}")
    out = {}
    f64 = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "hands_components",
           "hands_mean")
    for key in f64:
        try:
            a = np.array(getattr(m, key), dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{key} is not a float array ({e})") from None
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{key} has non-finite values")
        out[key] = a
    for key in ("parents", "faces", "tip_vertex_ids"):
        out[key] = np.array(getattr(m, key), dtype=np.int64)
    v = out["v_template"].shape[0] if out["v_template"].ndim == 2 else -1
    expect = {
        "v_template": (v, 3),
        "shapedirs": (v, 3, None),
        "posedirs": (v, 3, None),
        "J_regressor": (NUM_JOINTS, v),
        "weights": (v, NUM_JOINTS),
        "parents": (NUM_JOINTS,),
        "faces": (None, 3),
        "hands_components": (None, NUM_HAND_POSE),
        "hands_mean": (NUM_HAND_POSE,),
        "tip_vertex_ids": (5,),
    }
    for key, shape in expect.items():
        got = out[key].shape
        if len(got) != len(shape) or any(s is not None and g != s for g, s in zip(got, shape)):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{key} must have shape {want}, got {got}")
    if v < 1:
        raise ValueError("v_template is empty")
    if out["posedirs"].shape[2] not in (0, (NUM_JOINTS - 1) * 9):
        raise ValueError(f"posedirs needs 0 or 135 directions, got {out['posedirs'].shape[2]}")
    par = out["parents"]
    if par[0] != -1 or np.any(par[1:] < 0) or np.any(par[1:] >= np.arange(1, NUM_JOINTS)):
        raise ValueError(f"parents must be a tree with parents[0] = -1, parents[i] < i: {par}")
    for key in ("faces", "tip_vertex_ids"):
        if out[key].size and (out[key].min() < 0 or out[key].max() >= v):
            raise ValueError(f"{key} index out of range [0, {v})")
    num_comps = out["hands_components"].shape[0]
    if not 1 <= int(m.num_pca_comps) <= num_comps:
        raise ValueError(f"num_pca_comps must be in [1, {num_comps}], got {m.num_pca_comps}")
    return out
