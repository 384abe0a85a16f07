"""Subcommands of `egophi-sim` (see egophi.sim.cli)."""

import sys


def report_failures(failed: list[str], total: int) -> int:
    """Exit status of a batch over sequences: 0, or 2 after one line naming the failed ones."""
    if not failed:
        return 0
    print(f"egophi-sim: error: {len(failed)} of {total} sequence(s) failed: {', '.join(failed)}",
          file=sys.stderr)
    return 2
