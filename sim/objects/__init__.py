"""Articulated objects: the container, built-ins, mesh files, the mesh zoo, `load_object`.

May import: core, formats, geometry, physics, hands.
"""
