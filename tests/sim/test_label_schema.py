"""The label schema is the one declaration the label file, `Labels` and the readers follow."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from egophi.sim.core.errors import InputError
from egophi.sim.formats import label_schema as S
from egophi.sim.formats.labels import Labels, empty_outputs, read_labels, write_labels


def test_labels_fields_are_the_required_quantities_in_order():
    fields = [f.name for f in dataclasses.fields(Labels)]
    assert tuple(fields[:len(S.ARRAY_KEYS)]) == S.ARRAY_KEYS
    assert fields[len(S.ARRAY_KEYS):] == ["meta", "extra"]
    assert S.ARRAY_KEYS == ("left_force", "right_force", "left_contact", "right_contact",
                            "left_dist", "right_dist", "object_force", "object_contact")


def test_every_quantity_is_declared_once_and_completely():
    assert len(S.BY_KEY) == len(S.QUANTITIES)
    for q in S.QUANTITIES:
        assert q.mesh in (*S.MESHES, None) and q.since <= S.SCHEMA_VERSION and q.doc
        assert (q.since > 1) == q.optional
        group = S.groups(q.optional).get(q.sparse_group, ()) if q.mesh else ()
        assert (q in group) == (q.mesh is not None)
    assert S.SCHEMA in S.READ_SCHEMAS and S.SPARSE_LAYOUT in S.READ_LAYOUTS


def _labels(rng, F=3, V=(5, 4, 7), extra=True):
    out = empty_outputs(F, {"left": V[0], "right": V[1]}, V[2])
    for key in S.ARRAY_KEYS:
        q, a = S.BY_KEY[key], out[key]
        hit = rng.random(a.shape[:2]) < 0.4
        if q.dtype is bool:
            a[hit] = True
        else:
            a[hit] = rng.normal(size=(int(hit.sum()), *q.tail)).astype(q.dtype)
    arrays = {}
    if extra:
        sizes = {"left": V[0], "right": V[1], "object": V[2]}
        for q in S.QUANTITIES:
            if not q.optional:
                continue
            shape = (F, *q.tail) if q.mesh is None else (F, sizes[q.mesh], *q.tail)
            arrays[q.key] = (rng.random(shape) < 0.5 if q.dtype is bool
                             else rng.normal(size=shape).astype(q.dtype))
        for qs in S.groups(optional=True).values():  # a stored row is where the force is
            zero = rng.random(arrays[qs[0].key].shape[:2]) < 0.5
            for q in qs:
                arrays[q.key][zero] = 0
    return Labels(**out, meta={"schema": S.SCHEMA}, extra=arrays)


def test_round_trip_of_every_quantity(tmp_path):
    labels = _labels(np.random.default_rng(0))
    back = read_labels(write_labels(tmp_path / "l.npz", labels))
    for key in S.ARRAY_KEYS:
        np.testing.assert_array_equal(getattr(back, key), getattr(labels, key))
    assert set(back.extra) == set(labels.extra)
    for key, value in labels.extra.items():
        np.testing.assert_array_equal(back.extra[key], value.astype(S.BY_KEY[key].dtype))


def test_the_file_holds_only_stored_rows(tmp_path):
    labels = _labels(np.random.default_rng(1), extra=False)
    z = np.load(write_labels(tmp_path / "l.npz", labels))
    left = S.of_mesh("left")
    keep = np.zeros(labels.left_contact.shape, bool)
    for q in left:
        keep |= S.stored(q, getattr(labels, q.key))
    np.testing.assert_array_equal(z["left_index"], np.flatnonzero(keep))
    assert sorted(z.files) == sorted(
        ["layout", "meta"] + [f"{g}_{x}" for g, qs in S.groups(False).items()
                              for x in ("shape", "index", *(f"{q.field}_values" for q in qs))])


def test_reader_names_a_bad_quantity(tmp_path):
    labels = _labels(np.random.default_rng(2), extra=False)
    bad = labels.replace(left_force=labels.left_force[..., :2])
    path = tmp_path / "dense.npz"
    np.savez(path, **{k: getattr(bad, k) for k in S.ARRAY_KEYS})
    with pytest.raises(InputError, match=r"key left_force: shape \(3, 5, 2\), expected \(F,V,3\)"):
        read_labels(path)
    nan = labels.right_dist.copy()
    nan[0, 0] = np.nan
    np.savez(path, **{**{k: getattr(labels, k) for k in S.ARRAY_KEYS}, "right_dist": nan})
    with pytest.raises(InputError, match="key right_dist: NaN"):
        read_labels(path)
