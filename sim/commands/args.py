"""Arguments several `egophi-sim` commands share."""

from __future__ import annotations

import argparse


def add_sequence_io(p: argparse.ArgumentParser, sequence_help: str, out_help: str) -> None:
    """The required `--sequence SEQ.npz|DIR` input and `--out DIR` output root."""
    p.add_argument("--sequence", required=True, metavar="SEQ.npz|DIR", help=sequence_help)
    p.add_argument("--out", required=True, metavar="DIR", help=out_help)


def add_flags(p: argparse.ArgumentParser, *flags: tuple[str, str]) -> None:
    """On/off options, each `(--flag, help)`."""
    for flag, text in flags:
        p.add_argument(flag, action="store_true", help=text)


OBJECT_HELP = ("built-in object name (egophi-sim info lists them), zoo:NAME (a generated test "
               "mesh), an ARCTIC-layout template directory, or a mesh file (.obj .stl .ply .glb "
               ".gltf .off) read as a rigid object (in metres unless --units mm, or an "
               "object.json beside it, says otherwise)")


def add_object(p: argparse.ArgumentParser, *, required: bool = True, multiple: bool = False,
               help_text: str = "") -> None:
    """`--object` (several: `--object A B` or repeated; `--objects` is the same option) and
    `--units m|mm` for the mesh files among them, plus `--no-scale-check`: the one spelling of
    "an object" on every command (read the parsed values with `object_specs`/`load_objects`)."""
    from egophi.sim.commands.scale_check import add_scale_check

    names = ("--object", "--objects") if multiple else ("--object",)
    kw = {"action": "extend", "nargs": "+"} if multiple else {}
    p.add_argument(*names, dest="object", metavar="NAME|DIR|MESH", default=None,
                   required=required, help=" ".join(t for t in (help_text, OBJECT_HELP) if t),
                   **kw)
    p.add_argument("--units", choices=("m", "mm"), default=None,
                   help="units of the mesh file(s) given to --object (default: the object.json "
                        "beside the mesh, else m); built-ins and templates state their own")
    add_scale_check(p)


def object_specs(specs, units: str | None) -> list[str]:
    """The `load_object` specs of `--object` values: `--units` is attached to mesh files
    (`PATH#units=mm`, the form object sources record).

    Raises:
      InputError: `--units` given but no mesh file among the objects.
    """
    from egophi.sim.core.errors import InputError
    from egophi.sim.objects.mesh_file import is_mesh_file, split_units

    specs = [specs] if isinstance(specs, str) else list(specs or [])
    if units is not None and not any(is_mesh_file(s) for s in specs):
        raise InputError(f"--units {units} applies to mesh files; built-ins and templates give "
                         "their units in object.json")
    out = []
    for s in specs:
        path, own = split_units(s)
        out.append(f"{path}#units={units}" if units and is_mesh_file(s) and own is None else s)
    return out


def load_objects(specs, args: argparse.Namespace) -> list:
    """Load `--object` values (see `object_specs`); each is scale-checked unless
    `--no-scale-check` (egophi.sim.commands.scale_check)."""
    from egophi.sim.commands.scale_check import check_object
    from egophi.sim.objects.load import load_object

    objs = []
    for spec in object_specs(specs, getattr(args, "units", None)):
        obj = load_object(spec)
        if getattr(args, "scale_check", True):
            check_object(obj, spec)
        objs.append(obj)
    return objs
