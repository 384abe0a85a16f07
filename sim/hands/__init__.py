"""Hand models: MANO, the built-in hand, `load_hand`.

May import: core, formats, geometry, physics.
"""
