"""Reader of the official MANO pickles (chumpy objects included, without chumpy installed).

MANO files are licensed and never shipped; `egophi.sim.datasets.fixtures.mano` writes look-alikes for
tests. `load_mano` returns an `egophi.sim.hands.model.HandModel`.
"""

from __future__ import annotations

import functools
import io
import os
import pickle
import re
import warnings
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import SIDES
from egophi.sim.hands.model import MANO_TIP_VERTEX_IDS, NUM_JOINTS, TIP_PARENT_JOINTS, HandModel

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
