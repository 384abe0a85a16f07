"""The base: errors, atomic file I/O, rotations, cameras, lazy exports, process settings.

May import: no other package of egophi.
"""
