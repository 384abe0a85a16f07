"""The files both halves share: sequences, the dataset layout, label files.

May import: core.
"""
