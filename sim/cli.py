"""`egophi-sim`: the label simulator's command line.

Each subcommand lives in `egophi.sim.commands.<module>` with two functions:
`add_arguments(parser)` (cheap: no heavy imports) and `run(args) -> int | None`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from egophi.sim.errors import InputError

# name -> (module under egophi.sim.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "build-scene": ("build_scene", "hands + articulated object -> MJCF scene with soft contact"),
    "label": ("label", "per-vertex contact masks and forces for sequences (MJX / MuJoCo / exact)"),
    "balance": ("balance", "equilibrium labels: normal + tangential forces that balance the "
                           "object's motion (Newton–Euler, friction cones)"),
    "bench": ("bench", "speed against error of every labelling backend and setting"),
    "bench-balance": ("bench_balance", "equilibrium solver: frames/s, residuals, error against "
                                       "the float64 reference"),
    "synth": ("synth", "procedural grasp sequences with rendered egocentric images"),
    "show": ("show", "picture of a dataset frame: image beside 3D contact/force views"),
    "convert": ("convert", "convert ARCTIC / H2O data into sequence files and datasets"),
    "doctor": ("doctor", "check a dataset download before a long conversion"),
    "info": ("info", "build the built-in hands and objects and print a summary"),
}


def build_parser(commands: dict[str, tuple[str, str]] = COMMANDS, prog: str = "egophi-sim",
                 package: str = "egophi.sim.commands", description: str = "") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description or __doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_) in commands.items():
        try:
            mod = importlib.import_module(f"{package}.{module}")
        except ModuleNotFoundError as e:
            if e.name != f"{package}.{module}":
                raise
            continue  # command not available in this build
        p = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip(),
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str) -> int:
    """Parse, run, and turn user errors into one line on stderr and exit status 2."""
    args = parser.parse_args(argv)
    # Our loggers speak at INFO; third-party ones (PyOpenGL, absl, jax) only from WARNING.
    logging.basicConfig(level=logging.WARNING, format=f"{prog}: %(message)s")
    logging.getLogger("egophi").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        rc = args._run(args)
    except InputError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"{prog}: error: {e.filename or e}: file not found", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv, "egophi-sim")


if __name__ == "__main__":
    sys.exit(main())
