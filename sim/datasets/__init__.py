"""Datasets on disk: the frame writer, ARCTIC / H2O converters, doctor, `show`, fixtures.

May import: every package above `datasets` in docs/INTERFACES.md.
"""
