"""Build-scene: convex decomposition, the MJCF scene, its manifest and its configuration.

May import: core, formats, geometry, physics, hands, objects.
"""
