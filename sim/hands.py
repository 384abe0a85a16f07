"""Hand models: MANO-layout linear blend skinning (numpy and JAX) and the model loaders.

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

The only deliberate difference is the exact Rodrigues map (see `egophi.sim.rotation`).

MANO files are licensed and never shipped; `load_mano` reads the official pickles (chumpy objects
included) without chumpy installed, and `egophi.sim.fixtures.mano` writes look-alikes for tests.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import os
import pickle
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from egophi.sim.errors import InputError
from egophi.sim.rotation import axis_angle_to_matrix, axis_angle_to_matrix_jax

NUM_JOINTS = 16
NUM_HAND_POSE = 45
# MANO's kinematic tree: 0 wrist; 1-3 index; 4-6 middle; 7-9 pinky; 10-12 ring; 13-15 thumb.
MANO_PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], dtype=np.int64)
# smplx `vertex_ids['mano']`, in the order smplx appends them to the 16 joints.
MANO_TIP_VERTEX_IDS = np.array([744, 320, 443, 554, 671], dtype=np.int64)
TIP_NAMES = ("thumb", "index", "middle", "ring", "pinky")
# Last joint of each finger chain, in the order of TIP_NAMES.
TIP_PARENT_JOINTS = np.array([15, 3, 6, 12, 9], dtype=np.int64)
SIDES = ("right", "left")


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


# ------------------------------------------------------------------------- MANO pickles

MANO_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table",
             "f", "hands_components", "hands_mean")


class _ChumpyStub:
    """Stand-in for any chumpy class: keeps the pickled state so the array can be read back."""

    def __setstate__(self, state):
        self.__dict__["_pickled_state"] = state


@functools.cache
def _stub_class(module: str, name: str) -> type:
    return type(name, (_ChumpyStub,), {"__module__": module})


# Globals an official MANO pickle may name (module → names; None = any name in it).
_ALLOWED = {
    "numpy": None, "numpy.core.multiarray": None, "numpy._core.multiarray": None,
    "numpy.core.numeric": None, "numpy._core.numeric": None,
    "copyreg": {"_reconstructor"}, "copy_reg": {"_reconstructor"},
    "_codecs": {"encode"},  # protocol-2 pickles written by python 3 store bytes this way
    "builtins": {"object", "set", "frozenset", "slice", "complex", "bytearray", "list", "dict",
                 "tuple"},
    "__builtin__": {"object", "set", "frozenset", "slice", "complex", "bytearray", "list",
                    "dict", "tuple"},
}


class _MANOUnpickler(pickle.Unpickler):
    """Unpickler for MANO files: chumpy classes become stubs, scipy.sparse maps to today's scipy,
    and nothing else but numpy/builtin containers may be constructed."""

    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return _stub_class(module, name)
        if module == "scipy.sparse" or module.startswith("scipy.sparse."):
            import scipy.sparse

            if hasattr(scipy.sparse, name):  # csc.csc_matrix and _csc.csc_matrix alike
                return getattr(scipy.sparse, name)
        allowed = _ALLOWED.get(module, ())
        if allowed is None or name in allowed:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load global {module}.{name}")


def _to_array(value, key: str, path) -> np.ndarray:
    """ndarray / scipy sparse / chumpy stub → dense ndarray (InputError if impossible)."""
    seen = 0
    while isinstance(value, _ChumpyStub):
        state = value.__dict__.get("_pickled_state")
        if isinstance(state, tuple) and state and isinstance(state[0], dict):
            state = state[0]
        if not isinstance(state, dict) or "x" not in state:
            raise InputError(
                f"key '{key}': chumpy object {type(value).__name__} has no stored value 'x'", path
            )
        value = state["x"]
        seen += 1
        if seen > 8:
            raise InputError(f"key '{key}': nested chumpy objects too deep", path)
    try:
        import scipy.sparse

        if scipy.sparse.issparse(value):
            value = value.toarray()
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"dtype {arr.dtype} is not numeric")
        return arr
    except Exception as e:
        raise InputError(f"key '{key}': not an array ({type(e).__name__}: {e})", path) from None


def read_mano_pickle(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the required arrays of an official MANO pickle (no chumpy needed).

    Args:
      path: MANO_RIGHT.pkl / MANO_LEFT.pkl (python-2 latin1 pickle) or a fixture of that layout.

    Returns:
      Dict of dense ndarrays for the keys in `MANO_KEYS` (J_regressor densified).

    Raises:
      InputError: unreadable or truncated file, missing key, non-array value.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("MANO file not found", path)
    try:
        raw = path.read_bytes()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy.core / scipy.sparse.csc deprecation shims
            data = _MANOUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except Exception as e:  # UnpicklingError, EOFError, ValueError, ...
        raise InputError(f"not a readable MANO pickle ({type(e).__name__}: {e})", path) from None
    if not isinstance(data, dict):
        raise InputError(f"MANO pickle must hold a dict, found {type(data).__name__}", path)
    missing = [k for k in MANO_KEYS if k not in data]
    if missing:
        raise InputError(f"missing key(s) {', '.join(repr(k) for k in missing)}", path)
    return {k: _to_array(data[k], k, path) for k in MANO_KEYS}


def _side_from_name(path: Path) -> str | None:
    name = path.name.upper()
    if re.search(r"LEFT", name):
        return "left"
    if re.search(r"RIGHT", name):
        return "right"
    return None


def _needs_left_fix(left_shapedirs, left_template, path: Path) -> bool:
    """Whether a left MANO file carries smplx issue #48 (shapedirs[:, 0, :] copied from right).

    Rule 1 (decisive when MANO_RIGHT.pkl sits beside the left file), verbatim from ARCTIC /
    Hand4Whole / HaMeR: flip iff ``Σ |left.shapedirs[:, 0, :] - right.shapedirs[:, 0, :]| < 1``.
    Rule 2 (no right file): in a consistent model the first shape direction (overall size) moves
    vertices away from the centroid along x and z alike, so the correlations of
    ``shapedirs[:, 0, 0]`` with ``x - mean x`` and of ``shapedirs[:, 2, 0]`` with ``z - mean z``
    share a sign; the buggy file has them opposite.
    """
    right = path.with_name(re.sub("LEFT", "RIGHT", path.name, flags=re.IGNORECASE))
    if right != path and right.is_file():
        try:
            rsd = read_mano_pickle(right)["shapedirs"]
        except InputError:
            rsd = None
        if rsd is not None and rsd.shape == left_shapedirs.shape:
            return float(np.abs(left_shapedirs[:, 0, :] - rsd[:, 0, :]).sum()) < 1.0
    centred = left_template - left_template.mean(axis=0)
    cx = np.corrcoef(left_shapedirs[:, 0, 0], centred[:, 0])[0, 1]
    cz = np.corrcoef(left_shapedirs[:, 2, 0], centred[:, 2])[0, 1]
    return bool(np.isfinite(cx) and np.isfinite(cz) and cx * cz < 0)


def _find_tips(weights, v_template, J_regressor) -> np.ndarray:
    """Fingertip vertices for non-778-vertex models: per finger, the vertex mostly skinned to the
    finger's last joint that lies farthest from that joint."""
    joints = J_regressor @ v_template
    tips = []
    for j in TIP_PARENT_JOINTS:
        cand = np.flatnonzero(np.argmax(weights, axis=1) == j)
        if cand.size == 0:
            cand = np.arange(len(v_template))
        d = np.linalg.norm(v_template[cand] - joints[j], axis=1)
        tips.append(int(cand[np.argmax(d)]))
    return np.array(tips, dtype=np.int64)


def load_mano(
    path: str | os.PathLike,
    use_pca: bool = False,
    num_pca_comps: int = 45,
    flat_hand_mean: bool = False,
    side: str | None = None,
    fix_left_shapedirs: bool | None = None,
) -> HandModel:
    """Load an official MANO pickle (or a fixture in its layout) as a HandModel.

    Args:
      path: MANO_RIGHT.pkl or MANO_LEFT.pkl.
      use_pca: hand_pose holds PCA coefficients (as smplx: off when num_pca_comps == 45).
      num_pca_comps: number of PCA coefficients.
      flat_hand_mean: zero pose = flat template instead of hands_mean.
      side: "right" / "left"; default from the file name (MANO_LEFT / MANO_RIGHT), else from
        the geometry (MANO's right hand has its fingers toward -x of the wrist).
      fix_left_shapedirs: negate ``shapedirs[:, 0, :]`` of a left model (smplx issue #48); None
        decides as `_needs_left_fix` documents; ignored for right models.

    Returns:
      HandModel named ``mano:<path>``.

    Raises:
      InputError: unreadable file, missing key, wrong shape, non-finite values, bad options.
    """
    path = Path(path)
    d = read_mano_pickle(path)
    v_template = d["v_template"].astype(np.float64)
    if v_template.ndim != 2 or v_template.shape[1] != 3 or len(v_template) < 1:
        raise InputError(f"key 'v_template' must have shape (V, 3), got {v_template.shape}", path)
    num_verts = len(v_template)
    kin = d["kintree_table"]
    if kin.ndim != 2 or kin.shape != (2, NUM_JOINTS):
        raise InputError(f"key 'kintree_table' must have shape (2, 16), got {kin.shape}", path)
    parents = kin[0].astype(np.int64)
    parents[0] = -1  # stored as uint32 4294967295
    if side is None:
        side = _side_from_name(path)
    shapedirs = d["shapedirs"].astype(np.float64)
    expected = {"shapedirs": (num_verts, 3, None), "J_regressor": (NUM_JOINTS, num_verts),
                "weights": (num_verts, NUM_JOINTS)}
    for key, shape in expected.items():
        got = d[key].shape
        if len(got) != len(shape) or any(s is not None and g != s for g, s in zip(got, shape)):
            raise InputError(f"key '{key}' has shape {got}, expected {shape}", path)
    if side is None:
        joints = d["J_regressor"] @ v_template
        side = "right" if joints[[1, 4, 7, 10], 0].mean() < joints[0, 0] else "left"
    if side not in SIDES:
        raise InputError(f"side must be 'right' or 'left', got {side!r}", path)
    if side == "left" and np.all(np.isfinite(shapedirs)):
        fix = fix_left_shapedirs
        if fix is None:
            fix = _needs_left_fix(shapedirs, v_template, path)
        if fix:
            shapedirs = shapedirs.copy()
            shapedirs[:, 0, :] *= -1
    tips = MANO_TIP_VERTEX_IDS if num_verts == 778 else None
    if tips is None:
        tips = _find_tips(d["weights"], v_template, d["J_regressor"])
    try:
        return HandModel(
            name=f"mano:{path}",
            side=side,
            v_template=v_template,
            shapedirs=shapedirs,
            posedirs=d["posedirs"],
            J_regressor=d["J_regressor"],
            weights=d["weights"],
            parents=parents,
            faces=d["f"].astype(np.int64),
            hands_components=d["hands_components"],
            hands_mean=d["hands_mean"].reshape(-1),
            tip_vertex_ids=tips,
            use_pca=bool(use_pca),
            num_pca_comps=int(num_pca_comps),
            flat_hand_mean=bool(flat_hand_mean),
        )
    except ValueError as e:
        raise InputError(str(e), path) from None


def builtin_hand(side: str = "right", **options) -> HandModel:
    """The built-in procedural hand (see `egophi.sim.builtin_hand`)."""
    from egophi.sim.builtin_hand import builtin_hand as _builtin

    return _builtin(side, **options)


def load_hand(spec: str | os.PathLike = "builtin", side: str = "right", **options) -> HandModel:
    """Resolve a hand spec: "builtin", a directory holding MANO_{RIGHT,LEFT}.pkl, or a .pkl.

    Args:
      spec: "builtin" | MANO model directory | path to a MANO pickle.
      side: "right" | "left" (for a .pkl, must agree with what the file name says).
      **options: use_pca, num_pca_comps, flat_hand_mean (and fix_left_shapedirs for MANO).

    Returns:
      HandModel.

    Raises:
      InputError: unknown spec, missing file, side mismatch, bad MANO file.
    """
    if side not in SIDES:
        raise InputError(f"hand side must be 'right' or 'left', got {side!r}")
    if str(spec) == "builtin":
        options.pop("fix_left_shapedirs", None)
        return builtin_hand(side, **options)
    path = Path(spec)
    if path.is_dir():
        path = path / f"MANO_{side.upper()}.pkl"
        if not path.is_file():
            raise InputError(f"no MANO_{side.upper()}.pkl in the MANO directory", spec)
    elif path.suffix.lower() != ".pkl":
        raise InputError("hand model must be 'builtin', a MANO directory or a .pkl file", spec)
    named = _side_from_name(path)
    if named is not None and named != side:
        raise InputError(f"file is a {named} hand model, but the {side} hand was asked for", path)
    return load_mano(path, side=side, **options)
