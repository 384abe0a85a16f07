"""Equilibrium labels: object dynamics, the friction-cone solver, its reference.

May import: every package above `equilibrium` in docs/INTERFACES.md.
"""
