"""The object container: a rigid or one-hinge articulated triangle mesh, and its posing.

An object is one triangle mesh whose vertices are split into a static base (part 0) and at most
one moving part (part 1) that turns about a hinge. The posed vertex of frame f is

    v = R(rot_f) · A(arti_f) · v_template + trans_f,

where `A` rotates the moving part by `arti_f` radians about `axis` through `pivot`.
Reading objects from files is `egophi.sim.objects.load`; this module does no I/O.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from egophi.sim.core.errors import InputError


def _rotation_np(aa: np.ndarray) -> np.ndarray:
    from egophi.sim.core.rotation import axis_angle_to_matrix

    return axis_angle_to_matrix(aa)


def _rotation_jax(aa):
    from egophi.sim.core.rotation import axis_angle_to_matrix_jax

    return axis_angle_to_matrix_jax(aa)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)  # own copy: the object is immutable, callers may keep theirs
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class ArticulatedObject:
    """Template of a rigid or one-hinge articulated object (arrays are read-only).

    Attributes:
      name: object name (built-in name or template directory name).
      verts: (V_O,3) float64 template vertices, metres, object frame.
      faces: (T,3) int64 triangles, outward-oriented (as given by the template).
      parts: (V_O,) int64, 0 = static base, 1 = moving part (normalized from the raw ids).
      axis: (3,) float64 unit hinge axis, object frame.
      pivot: (3,) float64 a point on the hinge axis, metres.
      arti_range: (2,) float64 articulation limits, radians.
      mass: total mass, kg.
      source: template directory, or `builtin:NAME`.
      raw_parts: (V_O,) int64 part ids as read from parts.json (zeros without one).
      description: free text from object.json.
    """

    name: str
    verts: np.ndarray
    faces: np.ndarray
    parts: np.ndarray
    axis: np.ndarray
    pivot: np.ndarray
    arti_range: np.ndarray
    mass: float
    source: str
    raw_parts: np.ndarray | None = None
    description: str = ""

    def __post_init__(self):
        verts = np.asarray(self.verts, np.float64)
        faces = np.asarray(self.faces, np.int64)
        parts = np.asarray(self.parts, np.int64)
        axis = np.asarray(self.axis, np.float64)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ValueError(f"verts must be (V,3), got {verts.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (T,3), got {faces.shape}")
        if parts.shape != (len(verts),) or not np.isin(parts, (0, 1)).all():
            raise ValueError(f"parts must be (V,) = ({len(verts)},) of 0/1, got shape {parts.shape}")
        norm = np.linalg.norm(axis)
        if axis.shape != (3,) or not norm > 0:
            raise ValueError(f"axis must be a non-zero (3,) vector, got {axis}")
        raw = parts if self.raw_parts is None else np.asarray(self.raw_parts, np.int64)
        for name, value in (("verts", verts), ("faces", faces), ("parts", parts),
                            ("axis", axis / norm), ("pivot", np.asarray(self.pivot, np.float64).reshape(3)),
                            ("arti_range", np.asarray(self.arti_range, np.float64).reshape(2)),
                            ("raw_parts", raw)):
            object.__setattr__(self, name, _readonly(value))
        object.__setattr__(self, "mass", float(self.mass))

    # ------------------------------------------------------------------ structure
    @property
    def num_verts(self) -> int:
        """V_O."""
        return len(self.verts)

    @property
    def num_parts(self) -> int:
        """P: 1 for a rigid object, 2 with a moving part."""
        return 2 if self.parts.any() else 1

    @functools.cached_property
    def moving_mask(self) -> np.ndarray:
        """(V_O,) bool: vertices of the moving part."""
        return _readonly(self.parts == 1)

    @functools.cached_property
    def face_parts(self) -> np.ndarray:
        """(T,) int64 part of each face: the part of the majority of its three vertices.

        ARCTIC meshes may hold a few triangles that connect the two parts; they are given to the
        part holding two of their vertices (and stretch when the object articulates).
        """
        return _readonly((self.parts[self.faces].sum(axis=1) >= 2).astype(np.int64))

    @property
    def spanning_faces(self) -> np.ndarray:
        """(T,) bool: faces with vertices in both parts."""
        p = self.parts[self.faces]
        return p.min(axis=1) != p.max(axis=1)

    def part_mesh(self, part: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One part as its own mesh.

        Args:
          part: 0 (static) or 1 (moving).

        Returns:
          verts (V_p,3) template vertices, faces (T_p,3) indexing them, and vertex_ids (V_p,)
          the template index of each vertex (faces by `face_parts`).
        """
        faces = self.faces[self.face_parts == part]
        ids = np.unique(faces)
        remap = np.full(self.num_verts, -1, np.int64)
        remap[ids] = np.arange(len(ids))
        return self.verts[ids], remap[faces], ids

    # ------------------------------------------------------------------ posing
    def articulation(self, arti) -> np.ndarray:
        """(F,4,4) transforms of the moving part in the object frame, `A(arti)`."""
        arti = np.asarray(arti, np.float64).reshape(-1)
        out = np.broadcast_to(np.eye(4), (len(arti), 4, 4)).copy()
        ra = _rotation_np(self.axis[None] * arti[:, None])
        out[:, :3, :3] = ra
        out[:, :3, 3] = self.pivot - ra @ self.pivot
        return out

    def pose(self, arti, rot, trans) -> np.ndarray:
        """Posed vertices, `R(rot) · A(arti) · v + trans` (numpy float64).

        Args:
          arti: (F,) articulation angles, radians (a scalar broadcasts).
          rot: (F,3) axis-angle object rotations (or (3,)).
          trans: (F,3) object translations, metres (or (3,)).

        Returns:
          (F,V_O,3) float64 vertices.
        """
        tf = self.part_transforms(arti, rot, trans)
        out = np.empty((tf.shape[0],) + self.verts.shape)
        for p, idx in enumerate(self._part_index):
            out[:, idx] = self.verts[idx] @ tf[:, p, :3, :3].transpose(0, 2, 1) + tf[:, p, None, :3, 3]
        return out

    @functools.cached_property
    def _part_index(self) -> list[slice | np.ndarray]:
        """Vertices of each part: a slice where they are contiguous (faster to scatter)."""
        out = []
        for p in range(self.num_parts):
            idx = np.flatnonzero(self.parts == p)
            contiguous = idx.size and idx[-1] - idx[0] + 1 == idx.size
            out.append(slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx)
        return out

    def pose_jax(self, arti, rot, trans):
        """JAX twin of `pose`: jit-able and differentiable in arti, rot and trans.

        Args:
          arti: (F,) radians; rot: (F,3) axis-angle; trans: (F,3) metres (jax or numpy).

        Returns:
          (F,V_O,3) jax array in the dtype of the inputs (float32 unless x64 is enabled).
        """
        import jax.numpy as jnp

        arti = jnp.reshape(jnp.asarray(arti), (-1,))
        rot = jnp.reshape(jnp.asarray(rot), (-1, 3))
        trans = jnp.reshape(jnp.asarray(trans), (-1, 3))
        dtype = jnp.result_type(arti, rot, trans, jnp.float32)
        verts = jnp.asarray(self.verts, dtype)
        pivot = jnp.asarray(self.pivot, dtype)
        ra = _rotation_jax(jnp.asarray(self.axis, dtype)[None] * arti[:, None].astype(dtype))
        moved = jnp.einsum("fij,vj->fvi", ra, verts - pivot) + pivot
        local = jnp.where(jnp.asarray(self.moving_mask)[None, :, None], moved, verts[None])
        return jnp.einsum("fij,fvj->fvi", _rotation_jax(rot.astype(dtype)), local) + trans[:, None]

    def part_transforms(self, arti, rot, trans) -> np.ndarray:
        """World ← template transform of each part (numpy float64).

        Args:
          arti: (F,) radians; rot: (F,3) axis-angle; trans: (F,3) metres (scalars/(3,) broadcast).

        Returns:
          (F,P,4,4): `[:, 0]` the static part (`[R | t]`), `[:, 1]` the moving part
          (`[R | t] · A(arti)`) when P = 2. Applying `[:, p]` to the template vertices of part p
          gives `pose`.
        """
        arti, rot, trans = _pose_args(arti, rot, trans)
        base = np.broadcast_to(np.eye(4), (len(arti), 4, 4)).copy()
        base[:, :3, :3] = _rotation_np(rot)
        base[:, :3, 3] = trans
        if self.num_parts == 1:
            return base[:, None]
        return np.stack([base, base @ self.articulation(arti)], axis=1)


def _pose_args(arti, rot, trans) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arti = np.asarray(arti, np.float64)
    rot = np.asarray(rot, np.float64)
    trans = np.asarray(trans, np.float64)
    if arti.ndim > 1 or rot.shape[-1:] != (3,) or rot.ndim > 2 or trans.shape[-1:] != (3,) or trans.ndim > 2:
        raise ValueError(f"expected arti (F,), rot (F,3), trans (F,3); got {arti.shape}, "
                         f"{rot.shape}, {trans.shape}")
    F = np.broadcast_shapes(arti.shape, rot.shape[:-1], trans.shape[:-1])
    F = F[0] if F else 1
    return (np.broadcast_to(arti, (F,)), np.broadcast_to(rot, (F, 3)),
            np.broadcast_to(trans, (F, 3)))


# ---------------------------------------------------------------------- mesh checks
def check_watertight(obj: ArticulatedObject) -> None:
    """Require every part to be a closed, consistently wound, outward-facing surface.

    Every undirected edge of a part's faces must be used by exactly two faces, in opposite
    directions, and the part's signed volume must be positive.

    Raises:
      InputError: naming the template (`obj.source`), the part and the problem.
    """
    label = {0: "static part", 1: "moving part"}
    for p in range(obj.num_parts):
        verts, faces, _ = obj.part_mesh(p)
        what = f"{label[p]} ({len(faces)} faces)"
        if len(faces) == 0:
            raise InputError(f"{what} has no faces", obj.source)
        directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        undirected = np.sort(directed, axis=1)
        _, counts = np.unique(undirected, axis=0, return_counts=True)
        open_edges, nonmanifold = int((counts == 1).sum()), int((counts > 2).sum())
        if open_edges or nonmanifold:
            raise InputError(f"{what} is not watertight: {open_edges} open edges, "
                             f"{nonmanifold} edges shared by more than two faces", obj.source)
        _, dcounts = np.unique(directed, axis=0, return_counts=True)
        if (dcounts > 1).any():
            raise InputError(f"{what} has inconsistent winding ({int((dcounts > 1).sum())} edges "
                             "run the same way in both of their faces)", obj.source)
        a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
        volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)
        if not volume > 0:
            raise InputError(f"{what} has non-positive volume {volume:.3g} m^3 (inward normals?)",
                             obj.source)
    n_span = int(obj.spanning_faces.sum())
    if n_span:
        raise InputError(f"{n_span} faces connect the static and the moving part", obj.source)
