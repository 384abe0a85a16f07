"""Mesh geometry: triangle kernels, inside tests, mesh checks, primitives, exact grids.

Owns the point-triangle kernels, ray-crossing and winding-number inside tests, the mesh report,
closed mesh primitives, and the exact nearest-triangle (`tri_grid*`) and k-nearest-vertex grids.
May import: core, formats.
"""
