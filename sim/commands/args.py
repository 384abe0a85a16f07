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
