"""Labelling: per-frame inputs, the stages, the sequence driver, backends, Ray sharding.

May import: every package above `label` in docs/INTERFACES.md.
"""
