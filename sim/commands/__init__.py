"""Subcommands of `egophi-sim` (see egophi.sim.cli)."""
