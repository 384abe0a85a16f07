"""`egophi-sim`: the label simulator's command line.

Each subcommand lives in `egophi.sim.commands.<module>` with two functions:
`add_arguments(parser)` (cheap: no heavy imports) and `run(args) -> int | None`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import textwrap

from egophi.sim.core.errors import InputError

# name -> (module under egophi.sim.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "build-scene": ("build_scene", "hands + articulated object -> MJCF scene with soft contact"),
    "label": ("label", "per-vertex contact masks and forces for sequences (MJX / MuJoCo / exact)"),
    "balance": ("balance", "equilibrium labels: normal + tangential forces that balance the "
                           "object's motion (Newton–Euler, friction cones)"),
    "bench": ("bench", "speed against error of every labelling backend and setting"),
    "bench-zoo": ("bench_zoo", "exact candidates against the approximate knn mode on the "
                               "generated mesh zoo"),
    "bench-balance": ("bench_balance", "equilibrium solver: frames/s, residuals, error against "
                                       "the float64 reference"),
    "synth": ("synth", "procedural grasp sequences with rendered egocentric images"),
    "show": ("show", "picture of a dataset frame: image beside 3D contact/force views"),
    "convert": ("convert", "convert ARCTIC / H2O data into sequence files and datasets"),
    "doctor": ("doctor", "check a dataset download before a long conversion"),
    "info": ("info", "build the built-in hands and objects and print a summary"),
}


DOCS_HINT = ("Design, file formats, units and the label law: docs/DESIGN.md in the repository "
             "(README.md links it).")


class HelpFormatter(argparse.HelpFormatter):
    """Help text that states each default once, only where one exists, and wraps on words.

    argparse's `ArgumentDefaultsHelpFormatter` appends "(default: X)" to every option: twice where
    the text already names its default, "(default: None)" on required options, and
    "(default: True)" on `--no-X` switches (which reads as the opposite of the truth). Here a
    default is appended only to options that take a value, are optional, have a real default
    and whose text does not mention one; words (option names, comma lists) are never split.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (not action.option_strings or action.required or action.nargs == 0
                or default is None or default is argparse.SUPPRESS or default is False
                or default == [] or "default" in text.lower()):
            return text
        if isinstance(default, (list, tuple)):
            default = " ".join(str(d) for d in default)
        return f"{text} (default: {str(default).replace('%', '%%')})"

    def _split_lines(self, text: str, width: int) -> list[str]:
        text = " ".join(text.split())
        return textwrap.wrap(text, width, break_long_words=False, break_on_hyphens=False)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        # Paragraphs (blank-line separated) stay paragraphs; lines within one are re-flowed.
        paragraphs = [" ".join(p.split()) for p in text.strip().split("\n\n")]
        return "\n\n".join(textwrap.fill(p, width, initial_indent=indent,
                                         subsequent_indent=indent, break_long_words=False,
                                         break_on_hyphens=False) for p in paragraphs if p)


def add_verbose(parser: argparse.ArgumentParser, top: bool = False) -> None:
    """`-v/--verbose` (accepted before and after the command name)."""
    parser.add_argument("-v", "--verbose", action="store_true",
                        default=False if top else argparse.SUPPRESS,
                        help="show internal details (debug log of egophi and of the libraries "
                             "it uses); warnings are shown either way")


def build_parser(commands: dict[str, tuple[str, str]] = COMMANDS, prog: str = "egophi-sim",
                 package: str = "egophi.sim.commands", description: str = "") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description or __doc__.splitlines()[0],
                                     formatter_class=HelpFormatter, epilog=DOCS_HINT)
    add_verbose(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_) in commands.items():
        try:
            mod = importlib.import_module(f"{package}.{module}")
        except ModuleNotFoundError as e:
            if e.name != f"{package}.{module}":
                raise
            continue  # command not available in this build
        p = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip(),
                           formatter_class=HelpFormatter,
                           epilog=getattr(mod, "EPILOG", DOCS_HINT))
        mod.add_arguments(p)
        add_verbose(p)
        p.set_defaults(_run=mod.run)
    return parser


def configure_logging(prog: str, verbose: bool = False) -> None:
    """Our loggers at INFO (DEBUG with -v); third-party ones only from WARNING (DEBUG with -v)."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format=f"{prog}: %(message)s" if not verbose else
                        f"{prog}: %(name)s: %(message)s", force=True)
    logging.getLogger("egophi").setLevel(logging.DEBUG if verbose else logging.INFO)
    if verbose:  # even with -v, these libraries' per-call debug chatter hides ours
        for name in ("jax._src", "matplotlib", "PIL", "h5py", "urllib3", "asyncio"):
            logging.getLogger(name).setLevel(logging.INFO)


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str) -> int:
    """Parse, run, and turn user errors into one line on stderr and exit status 2."""
    args = parser.parse_args(argv)
    configure_logging(prog, verbose=bool(getattr(args, "verbose", False)))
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
