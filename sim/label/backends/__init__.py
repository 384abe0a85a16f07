"""The labelling backends: MJX (one device or sharded), C MuJoCo, the reference.

May import: what `label` may, and the rest of `label`.
"""
