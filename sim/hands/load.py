"""Hand models: one entry point (`load_hand`) over the MANO loader and the built-in hand.

The container and skinning kernels live in `egophi.sim.hands.model`, the MANO pickle reader in
`egophi.sim.hands.mano` and the procedural hand in `egophi.sim.hands.builtin`; their public names are
re-exported here so that `egophi.sim.hands.load` stays the one place users import hands from.
"""

from __future__ import annotations

import os
from pathlib import Path

from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import SIDES
from egophi.sim.hands.builtin import builtin_hand as _builtin
from egophi.sim.hands.mano import _side_from_name, load_mano
from egophi.sim.hands.model import HandModel


def builtin_hand(side: str = "right", **options) -> HandModel:
    """The built-in procedural hand (see `egophi.sim.hands.builtin`)."""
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
