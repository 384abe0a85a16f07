"""`egophi-sim`: the label simulator's command line.

Each subcommand lives in `egophi.sim.commands.<module>` with two functions:
`add_arguments(parser)` (cheap: no heavy imports) and `run(args) -> int | None`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import textwrap

from egophi.sim.core.errors import InputError, Interrupted
from egophi.sim.core.outputs import Output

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
    "view": ("view", "local 3D web viewer of labels (frames, forces, camera) or a .rrd export"),
    "convert": ("convert", "convert ARCTIC / H2O data into sequence files and datasets"),
    "doctor": ("doctor", "check a dataset download before a long conversion"),
    "info": ("info", "build the built-in hands and objects and print a summary"),
}


# name -> the outputs it writes (egophi.sim.core.outputs: checked before any work, refused when
# something that is not ours is there). tests/sim/test_cli_safety.py fails for a command with
# an output option that is not declared here.
OUTPUTS: dict[str, tuple[Output, ...]] = {
    "build-scene": (Output("out", "dir", "scene"),),
    "label": (Output("out", "dir", "labels", ("dataset",)),),
    "balance": (Output("out", "dir", "labels", ("dataset",)),),
    "bench": (Output("out", "dir", "bench"),),
    "bench-zoo": (Output("out", "dir", "bench-zoo"),),
    "bench-balance": (Output("json", "file", "bench-balance-json"),),
    "synth": (Output("out", "dir", "dataset"),),
    "show": (Output("out", "file", "picture"),),
    "convert": (Output("out", "dir", "dataset"),),
    "info": (Output("out", "file", "info-json"),),
    "view": (Output("export", "file", "recording"),),
}

DOCS_HINT = ("Design, file formats, units and the label law: docs/DESIGN.md in the repository "
             "(README.md links it). An output that holds something this command did not write "
             "is refused, never replaced (DESIGN.md \"Bad input and faults\").")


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
                 package: str = "egophi.sim.commands", description: str = "",
                 outputs: dict[str, tuple[Output, ...]] | None = None) -> argparse.ArgumentParser:
    """The parser of `prog`: one subcommand per entry of `commands`, each knowing its outputs."""
    if outputs is None:
        outputs = OUTPUTS if commands is COMMANDS else {}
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
        p.set_defaults(_run=mod.run, _check=getattr(mod, "check_args", None),
                       _outputs=outputs.get(name, ()), _command=f"{prog} {name}",
                       _interrupted=getattr(mod, "interrupted", None))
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


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str,
            hard_exit: bool = False) -> int:
    """Parse, check the options and the outputs (egophi.sim.core.outputs), run, and turn user errors
    into one line on stderr and exit status 2; Ctrl-C into one line and status 130 (with
    `hard_exit`, the console scripts' case, the process ends there: `exit_now`)."""
    from egophi.sim.core.outputs import claim, finish

    def mark_outputs() -> None:  # what was written is ours; a failure here changes nothing
        try:
            finish(args, args._outputs, args._command)
        except OSError as e:
            logging.getLogger("egophi.sim.cli").debug("output marker not written: %s", e)

    if hard_exit:
        install_sigint_handler()
    args = parser.parse_args(argv)
    configure_logging(prog, verbose=bool(getattr(args, "verbose", False)))
    claimed = False
    try:
        if args._check is not None:  # option values, before anything is created
            args._check(args)
        claim(args, args._outputs, args._command)
        claimed = True
        rc = args._run(args)
    except InputError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        if claimed:
            mark_outputs()
        return 2
    except FileNotFoundError as e:
        print(f"{prog}: error: {e.filename or e}: file not found", file=sys.stderr)
        if claimed:
            mark_outputs()
        return 2
    except KeyboardInterrupt as e:
        if claimed:
            mark_outputs()
        print(f"{prog}: interrupted: {interrupt_message(args, e)}", file=sys.stderr)
        if hard_exit:
            exit_now(130)
        return 130
    mark_outputs()
    return int(rc or 0)


def interrupt_message(args: argparse.Namespace, e: KeyboardInterrupt) -> str:
    """What is finished and how to resume: the `Interrupted` text, the command's
    `interrupted(args)`, or the rule every command follows."""
    if isinstance(e, Interrupted) and str(e):
        return str(e)
    hook = getattr(args, "_interrupted", None)
    if hook is not None:
        try:
            return hook(args)
        except Exception:  # noqa: BLE001 - the message must not hide the interrupt
            pass
    return ("files already written are complete (each is written to a temporary name and "
            "renamed); nothing half-written is left; run the same command again")


def _in_finalizer(frame) -> bool:
    """Whether `frame` runs inside a garbage-collector callback, a `__del__` or a weakref
    callback (the standard library's, `weakref` / `_weakrefset`), where Python prints
    "Exception ignored" and drops an exception (seen: Ctrl-C during JAX's `_xla_gc_callback`,
    and during a `WeakKeyDictionary` entry's removal, was lost and the command ran on)."""
    import gc

    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        code = frame.f_code
        if (code in codes or code.co_name == "__del__"
                or code.co_filename.endswith(("weakref.py", "_weakrefset.py"))):
            return True
        frame = frame.f_back
    return False


def _on_sigint(signum, frame) -> None:
    """Ctrl-C: KeyboardInterrupt, except inside a finalizer, where it would be dropped; there
    it is delivered again 50 ms later, once the finalizer has returned."""
    if _in_finalizer(frame):
        import _thread
        import threading

        threading.Timer(0.05, _thread.interrupt_main).start()
        return
    raise KeyboardInterrupt


def install_sigint_handler() -> None:
    """`_on_sigint` for SIGINT (the console scripts; the main thread only)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)


def exit_now(status: int) -> None:
    """Leave without the interpreter's teardown.

    After Ctrl-C, C++ objects of the libraries (XLA's client and its thread pool, MuJoCo's
    renderer contexts) would be destroyed during interpreter exit while their worker threads
    still run: the "pure virtual method called / terminate called" abort (exit 134). Our own
    clean-up (temporary files, context managers) has already run while the exception unwound,
    so the streams are flushed and the process ends here. multiprocessing's own exit step runs
    first (pure Python: it releases the semaphores of a stopped process pool, which its
    resource tracker would otherwise report as leaked).
    """
    mp_util = sys.modules.get("multiprocessing.util")
    if mp_util is not None:
        try:
            mp_util._exit_function()
        except Exception:  # noqa: BLE001 - leaving is what matters here
            pass
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv, "egophi-sim", hard_exit=argv is None)


if __name__ == "__main__":
    sys.exit(main())
