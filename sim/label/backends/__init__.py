"""The labelling backends: MJX (one device or sharded), cpu (the exact grids on host processes),
the reference; `registry` names them and resolves the default `auto`.

May import: what `label` may, and the rest of `label`.
"""
