"""Subcommands of `egophi-learn`."""
