"""The label law: exact signed distance, surface queries, ContactParams, penalty forces.

May import: core, formats, geometry.
"""
