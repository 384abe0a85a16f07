"""`--help` of every command: each default stated once, none where none exists, words unbroken."""

from __future__ import annotations

import re

import pytest

from egophi.learn import cli as learn_cli
from egophi.sim import cli as sim_cli


def _subparsers(parser):
    for action in parser._actions:
        if action.__class__.__name__ == "_SubParsersAction":
            for name, sub in action.choices.items():
                yield name, sub
                yield from ((f"{name} {n}", s) for n, s in _subparsers(sub))


def _all_helps():
    sim = sim_cli.build_parser()
    learn = sim_cli.build_parser(learn_cli.COMMANDS, prog="egophi-learn",
                                 package="egophi.learn.commands")
    out = [("egophi-sim", sim.format_help()), ("egophi-learn", learn.format_help())]
    for prog, parser in (("egophi-sim", sim), ("egophi-learn", learn)):
        out += [(f"{prog} {name}", sub.format_help()) for name, sub in _subparsers(parser)]
    return out


HELPS = _all_helps()


@pytest.mark.parametrize("name, text", HELPS, ids=[n for n, _ in HELPS])
def test_help_states_defaults_once_and_truthfully(name, text):
    flat = " ".join(text.split())
    assert "(default: None)" not in flat
    assert "(default: True)" not in flat and "(default: False)" not in flat
    # one option's help = the text up to the next option line: at most one "(default: X)", and
    # never one appended right after the text's own default (the old "(default: 8) (default: 8)")
    for chunk in re.split(r"\n  (?=-)", text):
        one = " ".join(chunk.split())
        assert one.count("(default:") <= 1, chunk
        assert not re.search(r"default[^()]*\)\s*\(default: ", one), chunk
    assert "docs/DESIGN.md" in flat  # every page says where the design is written down


def test_long_words_are_not_split():
    bench = dict(HELPS)["egophi-sim bench"]
    assert "num_near_verts" in bench and "n um_near_verts" not in " ".join(bench.split())
    for name, text in HELPS:
        for line in text.splitlines():
            assert not re.search(r"(^|\s)-$", line.rstrip()), (name, line)  # no "--no-" + "cull"


def test_verbose_is_accepted_after_the_command(capsys):
    parser = sim_cli.build_parser()
    args = parser.parse_args(["info", "-v"])
    assert args.verbose is True
    assert parser.parse_args(["info"]).verbose is False
    assert parser.parse_args(["-v", "info"]).verbose is True
