"""Procedural grasp sequences: hand rig, grasp fit, object motion, rendering, jobs.

May import: every package above `synth` in docs/INTERFACES.md.
"""
