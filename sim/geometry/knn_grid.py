"""Exact k-nearest-vertex search through a precomputed uniform grid per rigid part.

The MJX refinement needs, for each in-zone hand vertex, the `K` nearest object template vertices
(articulated). A dense `(M, V_O)` distance matrix per frame is the largest memory term of the
labelling call, so each rigid part gets, once on the host, a uniform grid over its bounding box
(inflated by `reach`) whose cells list every part vertex that can be among the K nearest of any
point in the cell. Per point the device then only measures the distances to its cell's list.

Exactness (cell `B` with centre `c` and half-diagonal `h`, `d_K(c)` the distance from `c` to its
K-th nearest part vertex): for any `p` in `B`, the K nearest vertices of `p` lie within
`d_K(p) <= d_K(c) + h` of `p`, hence within `d_K(c) + 2h` of `c`. The cell's list is every part
vertex within that radius of `c` (a superset of the K nearest of any of its points), so the
grid's answer equals the brute-force one for every point inside the grid (ties aside). A point
outside a part's grid is farther than `reach` from every vertex of that part; `reach` is chosen
so that the points the labeller refines (within the sphere radius of the surface, plus slack)
have all their K nearest vertices inside it. Cells whose list would exceed `max_list` are
truncated to the `max_list` vertices nearest their centre and counted in `overflow_cells`.

The builder is numpy/scipy (host); `grid_nearest_jax` is the jit-able per-point lookup.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np


@functools.partial(jax.tree_util.register_dataclass)
@dataclass(frozen=True)
class PartGrid:
    """Uniform grid of candidate vertices of one rigid part, in the part's template frame.

    Attributes:
      lo:        (3,) float32        lower corner of the grid box (m).
      inv_cell:  () float32          1 / cell edge (1/m).
      shape:     (3,) int32          cells per axis (nx, ny, nz).
      cells:     (nx*ny*nz, C) int32 global object vertex ids per cell (-1 pad), x-major order.
    """

    lo: jax.Array
    inv_cell: jax.Array
    shape: jax.Array
    cells: jax.Array


@dataclass(frozen=True)
class GridStats:
    """Host-side build report of one part's grid.

    Attributes:
      cell:            cell edge, m.
      num_cells:       nx * ny * nz.
      list_len:        C, the padded list length.
      mean_len:        mean list length.
      overflow_cells:  cells within `radius` of the surface truncated to `max_list` (0: exact
        for every point within `radius` of the part's surface).
      reach:           inflation of the part's bounding box, m.
    """

    cell: float
    num_cells: int
    list_len: int
    mean_len: float
    overflow_cells: int
    reach: float


def object_reach(verts: np.ndarray, faces: np.ndarray, part_of_vert: np.ndarray, k: int,
                 radius: float) -> float:
    """Grid inflation (m) that keeps the K nearest exact for points within `radius` of the surface.

    A surface point lies within the longest edge `e` of some vertex `v` of its part, whose K
    nearest part vertices lie within `d_K(v)`; so a point within `radius` of the surface has K
    part vertices within `radius + e + max d_K` and no vertex of a part farther than that from
    it can be among its K nearest.

    Args:
      verts: (V,3) template vertices; faces: (T,3) triangles; part_of_vert: (V,) part labels.
      k: K; radius: distance from the surface to keep exact (m).
    """
    from scipy.spatial import cKDTree

    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    tri = verts[faces]
    edge = float(np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1), initial=0.0))
    dk = 0.0
    for part in np.unique(part_of_vert):
        pv = verts[np.asarray(part_of_vert) == part]
        kk = min(k, len(pv))
        d = cKDTree(pv).query(pv, k=kk)[0]
        dk = max(dk, float(np.max(d if d.ndim == 1 else d[:, -1])))
    return float(radius) + edge + dk + 1e-4


def build_part_grid(verts: np.ndarray, ids: np.ndarray, k: int, reach: float,
                    max_list: int = 128, max_cells: int = 500_000, radius: float | None = None,
                    max_edge: float = 0.0):
    """Grid of one rigid part.

    Args:
      verts: (V_p,3) template vertices of the part (object frame at arti = 0), m.
      ids: (V_p,) their global object vertex ids.
      k: K, nearest vertices wanted per point.
      reach: inflation of the part's bounding box, m (`object_reach`).
      radius: distance from the part's surface within which cells must be exact (m); cells
        entirely farther (outside or deep inside) may be truncated without counting as
        overflow. None: every cell must be exact.
      max_edge: longest edge of the part's triangles, m (bounds the surface distance from the
        nearest-vertex distance: `s(c) >= d_1(c) - max_edge`).
      max_list: longest list kept per cell (longer lists are truncated and counted).
      max_cells: cap on nx*ny*nz (the cell edge is halved while lists overflow and this allows).

    Returns:
      (numpy dict with lo, inv_cell, shape, cells; GridStats).
    """
    from scipy.spatial import cKDTree

    verts = np.asarray(verts, np.float64)
    ids = np.asarray(ids, np.int64)
    kk = min(k, len(verts))
    lo = verts.min(0) - reach
    ext = verts.max(0) + reach - lo
    tree = cKDTree(verts)
    cell = float(np.max(ext)) / 8.0
    while True:
        shape = np.maximum(1, np.ceil(ext / cell).astype(np.int64))
        n = int(np.prod(shape))
        g = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3)
        centres = lo + (g + 0.5) * cell
        dk = tree.query(centres, k=kk)[0]
        dk = dk.reshape(n, -1)
        half = 0.5 * np.sqrt(3.0) * cell
        r = dk[:, -1] + 2.0 * half + 1e-9  # d_K(c) + 2 h
        lens = tree.query_ball_point(centres, r, return_length=True)
        need = (np.ones(n, bool) if radius is None
                else dk[:, 0] - max_edge - half <= radius)
        longest = int(np.max(lens[need], initial=kk))
        if longest <= max_list or n * 2 > max_cells:
            break
        cell *= 0.7937005  # 2**(-1/3): twice the cells per step
    C = int(min(max_list, max(longest, kk)))
    cells = np.full((n, C), -1, np.int32)
    lists = tree.query_ball_point(centres, r)
    for i, lst in enumerate(lists):
        if len(lst) > C:  # truncated: keep the C nearest the centre
            lst = np.asarray(lst)
            order = np.argsort(np.sum((verts[lst] - centres[i]) ** 2, -1), kind="stable")
            lst = lst[order[:C]]
        cells[i, :len(lst)] = ids[np.asarray(lst, np.int64)]
    overflow = int(np.sum(need & (lens > C)))
    arrays = {"lo": lo.astype(np.float32), "inv_cell": np.float32(1.0 / cell),
              "shape": shape.astype(np.int32), "cells": cells}
    stats = GridStats(cell=cell, num_cells=n, list_len=C, mean_len=float(np.minimum(lens, C).mean()),
                      overflow_cells=overflow, reach=reach)
    return arrays, stats


def build_object_grids(obj, k: int, radius: float, max_list: int = 128):
    """Host-side `knn_grid` grids of an object's rigid parts (static part first).

    Args:
      obj: `ArticulatedObject` (verts, faces, parts).
      k: K nearest vertices.
      radius: distance from the surface up to which the K nearest must be exact, m.
      max_list: longest candidate list per cell.

    Returns:
      (list of numpy grid dicts, list of moving flags, list of `GridStats`).
    """
    verts = np.asarray(obj.verts, np.float64)
    moving = np.asarray(obj.parts) == 1
    reach = object_reach(verts, obj.faces, moving, k, radius)
    tri = verts[np.asarray(obj.faces, np.int64)]
    edge = float(np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1), initial=0.0))
    out, flags, stats = [], [], []
    for flag in (False, True):
        ids = np.nonzero(moving == flag)[0]
        if not ids.size:
            continue
        arrays, st = build_part_grid(verts[ids], ids, k, reach, max_list=max_list,
                                              radius=radius, max_edge=edge)
        out.append(arrays)
        flags.append(flag)
        stats.append(st)
    return out, flags, stats


def _cell_lists(grid: PartGrid, points_part: jax.Array) -> jax.Array:
    """(M,C) candidate ids of each point's cell; -1 rows for points outside the grid."""
    g = jnp.floor((points_part - grid.lo) * grid.inv_cell).astype(jnp.int32)
    inside = jnp.all((g >= 0) & (g < grid.shape), -1)
    g = jnp.clip(g, 0, grid.shape - 1)
    flat = (g[:, 0] * grid.shape[1] + g[:, 1]) * grid.shape[2] + g[:, 2]
    lst = grid.cells[flat]
    return jnp.where(inside[:, None], lst, -1)


def grid_nearest_jax(points, posed_verts, grids, to_part_frames, k: int):
    """(M,k) global ids of the k nearest posed object vertices of each point, via the grids.

    Args:
      points: (M,3) points in the object frame.
      posed_verts: (V_O,3) articulated object vertices, object frame.
      grids: sequence of `PartGrid`, one per rigid part.
      to_part_frames: sequence of callables mapping (M,3) object-frame points into each part's
        template frame (same order as `grids`).
      k: K.

    Returns:
      (M,k) int32 vertex ids; rows whose lists hold fewer than k vertices repeat the nearest
      found (or vertex 0 when none: such points are farther than every grid's reach).
    """
    kk = min(k, sum(int(g.cells.shape[1]) for g in grids))
    best_d, best_i = [], []
    for g, f in zip(grids, to_part_frames):  # per part: its list, then its k best (less memory)
        lists = _cell_lists(g, f(points))
        v = posed_verts[jnp.maximum(lists, 0)]
        d2 = jnp.where(lists >= 0, jnp.sum((v - points[:, None, :]) ** 2, -1), jnp.inf)
        neg, j = jax.lax.top_k(-d2, min(kk, lists.shape[1]))
        best_d.append(neg)
        best_i.append(jnp.take_along_axis(lists, j, 1))
    neg = jnp.concatenate(best_d, 1)
    cand = jnp.concatenate(best_i, 1)
    if len(grids) > 1:
        neg, j = jax.lax.top_k(neg, kk)
        cand = jnp.take_along_axis(cand, j, 1)
    # fewer than k valid: repeat the nearest (the one-ring union is unchanged by repeats)
    ids = jnp.maximum(jnp.where(jnp.isfinite(neg), cand, cand[:, :1]), 0)
    if kk < k:
        ids = jnp.concatenate([ids, jnp.broadcast_to(ids[:, :1], (ids.shape[0], k - kk))], 1)
    return ids
