"""MuJoCo offscreen rendering of posed hand meshes and an articulated object, with masks.

A render model (built with `mujoco.MjSpec`) holds each object part as a mesh geom on its own
mocap body (posed per frame from `ArticulatedObject.part_transforms`), each hand as one mesh
geom whose vertices are rewritten per frame (`model.mesh_vert` / `model.mesh_normal`, then
`mujoco.mjr_uploadMesh` on the renderer's context — verified with mujoco 4.0.1), a textured
table plane, a skybox, random lights and one camera whose intrinsics reproduce an OpenCV `K`
exactly (`focal_pixel`, `principal_pixel`, `sensor_size`, `resolution`; MuJoCo's principal
offset is measured from the image centre with the opposite sign of OpenCV's, and its camera
looks down −z with +y up, i.e. OpenCV's frame rotated by diag(1, −1, −1)). Segmentation
rendering gives the object / hand masks.

Headless GL: `ensure_gl_backend()` sets `MUJOCO_GL` before mujoco is imported: EGL when it
works, else OSMesa. Debian/Ubuntu packages: `libegl1 libegl-mesa0 libgl1` for EGL (Mesa's
software EGL works without a GPU), `libosmesa6` for the OSMesa fallback, plus `libglx-mesa0`
on minimal images.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np

_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"

# Segmentation labels of `RenderOutput.labels`.
BACKGROUND, OBJECT, LEFT, RIGHT = 0, 1, 2, 3
_HAND_LABEL = {"left": LEFT, "right": RIGHT}
_HAND_GROUP = {"left": 3, "right": 4}


def ensure_gl_backend() -> str:
    """Choose MuJoCo's headless GL backend (sets `MUJOCO_GL`) and return its name.

    A value already in the environment is kept. Otherwise EGL is tried in a subprocess (a
    failed EGL initialisation can abort the process) and OSMesa is used when it fails.

    Returns:
      The backend name ("egl", "osmesa", or the user's value).

    Raises:
      RuntimeError: mujoco was imported before a backend was chosen.
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        raise RuntimeError("mujoco was imported before MUJOCO_GL was set; set MUJOCO_GL=egl "
                           "(or osmesa) in the environment")
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        try:
            ok = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                                timeout=60).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    raise RuntimeError("no headless OpenGL: install libegl1 libegl-mesa0 (EGL) or libosmesa6")


@dataclass(frozen=True)
class RenderStyle:
    """Colours, textures and lights of one rendered sequence.

    Attributes:
      skin_rgba: (4,) hand colour, RGBA in [0, 1].
      object_rgba: (P,4) colour of each object part.
      table_rgb: (2,3) the two colours of the table texture.
      table_texture: "checker" or "flat".
      sky_rgb: (2,3) skybox gradient colours.
      light_dir: (L,3) directions of the directional lights (world, pointing from the light).
      light_diffuse: (L,3) their diffuse colours.
      ambient: (3,) ambient light.
    """

    skin_rgba: np.ndarray
    object_rgba: np.ndarray
    table_rgb: np.ndarray
    table_texture: str
    sky_rgb: np.ndarray
    light_dir: np.ndarray
    light_diffuse: np.ndarray
    ambient: np.ndarray


# Skin tones (sRGB, light to dark), from which a sequence draws and jitters.
_SKIN = np.array([[0.96, 0.80, 0.69], [0.90, 0.72, 0.58], [0.78, 0.57, 0.43],
                  [0.63, 0.44, 0.32], [0.45, 0.30, 0.21], [0.32, 0.21, 0.15]])


def random_style(rng: np.random.Generator, num_parts: int) -> RenderStyle:
    """Draw a random skin tone, object colours, table/sky textures and lighting."""
    skin = np.clip(_SKIN[rng.integers(len(_SKIN))] + rng.normal(0, 0.03, 3), 0, 1)
    table = rng.uniform(0.05, 0.9, (2, 3))
    # The object must stand out from the table and from the skin (thin objects vanish otherwise).
    for _ in range(50):
        base = rng.uniform(0.1, 0.95, 3)
        if min(np.abs(base - c).sum() for c in (*table, skin)) > 0.6:
            break
    parts = [base] + [np.clip(base + rng.normal(0, 0.15, 3), 0, 1) for _ in range(num_parts - 1)]
    num_lights = int(rng.integers(1, 4))
    dirs = np.stack([_unit(np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.5, 1.5)]))
                     for _ in range(num_lights)])
    diffuse = rng.uniform(0.3, 0.8, (num_lights, 1)) * np.clip(1 + rng.normal(0, 0.08, (num_lights, 3)), 0, 1.2)
    return RenderStyle(
        skin_rgba=np.append(skin, 1.0),
        object_rgba=np.concatenate([np.stack(parts), np.ones((num_parts, 1))], axis=1),
        table_rgb=table,
        table_texture="checker" if rng.random() < 0.6 else "flat",
        sky_rgb=rng.uniform(0.0, 1.0, (2, 3)),
        light_dir=dirs,
        light_diffuse=diffuse / max(1.0, num_lights * 0.6),
        ambient=np.full(3, rng.uniform(0.15, 0.4)),
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class RenderOutput:
    """One rendered frame.

    Attributes:
      rgb: (H,W,3) uint8 image.
      labels: (H,W) uint8 segmentation: 0 background, 1 object, 2 left hand, 3 right hand.
    """

    rgb: np.ndarray
    labels: np.ndarray

    @property
    def object_mask(self) -> np.ndarray:
        """(H,W) bool, pixels showing the object."""
        return self.labels == OBJECT


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V,3) of a triangle mesh."""
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(verts)
    for k in range(3):
        np.add.at(out, faces[:, k], fn)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 1e-20, norm, 1.0)


def _cv_to_mj_quat(world2cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera position and quaternion (w, x, y, z) of an OpenCV world2cam."""
    import mujoco

    rot = world2cam[:3, :3]
    pos = -rot.T @ world2cam[:3, 3]
    mj_rot = rot.T @ np.diag([1.0, -1.0, -1.0])  # columns: MuJoCo camera axes in world
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mj_rot).ravel())
    return pos, quat


@dataclass
class _HandSlot:
    mesh_id: int
    geom_id: int
    vert_adr: int
    normal_adr: int
    num_verts: int
    faces: np.ndarray


@dataclass
class FrameRenderer:
    """Renders frames of one sequence (fixed meshes, style and intrinsics).

    Build with `FrameRenderer.create(...)`; call `render(...)` per frame; `close()` at the end
    (or use it as a context manager).
    """

    model: object
    data: object
    renderer: object
    part_mocap: list[int]
    object_geoms: np.ndarray
    hands: dict[str, _HandSlot] = field(default_factory=dict)

    @classmethod
    def create(cls, part_verts: list[np.ndarray], part_faces: list[np.ndarray],
               hand_faces: dict[str, np.ndarray], hand_num_verts: dict[str, int], K: np.ndarray,
               image_size: tuple[int, int], style: RenderStyle, table_z: float = 0.0) -> FrameRenderer:
        """Build the render model and the offscreen context.

        Args:
          part_verts: per object part, (V_p,3) template vertices (metres).
          part_faces: per object part, (T_p,3) faces into its `part_verts`.
          hand_faces: side -> (T,3) faces of that hand's mesh.
          hand_num_verts: side -> number of hand vertices.
          K: (3,3) OpenCV intrinsics in pixels of `image_size`.
          image_size: (W, H).
          style: colours and lights.
          table_z: height of the table plane, world metres.

        Returns:
          A `FrameRenderer`.
        """
        ensure_gl_backend()
        import mujoco

        w, h = int(image_size[0]), int(image_size[1])
        spec = mujoco.MjSpec()
        spec.visual.global_.offwidth = max(w, 64)
        spec.visual.global_.offheight = max(h, 64)
        spec.visual.headlight.ambient = list(style.ambient)
        spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]
        spec.visual.headlight.specular = [0.05, 0.05, 0.05]
        spec.visual.quality.shadowsize = 2048
        # Fixed extent: the near/far planes scale with it (near = 1 cm, far = 50 m).
        spec.stat.extent = 1.0
        spec.stat.center = [0.0, 0.0, 0.0]
        spec.visual.map.znear = 0.01

        sky = spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                               builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, width=128, height=128)
        sky.rgb1, sky.rgb2 = list(style.sky_rgb[0]), list(style.sky_rgb[1])
        builtin = (mujoco.mjtBuiltin.mjBUILTIN_CHECKER if style.table_texture == "checker"
                   else mujoco.mjtBuiltin.mjBUILTIN_FLAT)
        tex = spec.add_texture(name="table", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=builtin,
                               width=256, height=256)
        tex.rgb1, tex.rgb2 = list(style.table_rgb[0]), list(style.table_rgb[1])
        mat = spec.add_material(name="table", texrepeat=[6, 6], reflectance=0.05)
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table"
        spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.01],
                                pos=[0, 0, table_z], material="table", contype=0, conaffinity=0)
        for i, (d, c) in enumerate(zip(style.light_dir, style.light_diffuse)):
            spec.worldbody.add_light(name=f"light{i}", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                                     pos=list(-0.8 * d), dir=list(d), diffuse=list(c),
                                     specular=[0.15, 0.15, 0.15], castshadow=(i == 0))

        shell = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        for p, (pv, pf) in enumerate(zip(part_verts, part_faces)):
            mesh = spec.add_mesh(name=f"part{p}", inertia=shell)
            mesh.uservert = np.asarray(pv, np.float64).ravel().tolist()
            mesh.userface = np.asarray(pf, np.int64).ravel().tolist()
            body = spec.worldbody.add_body(name=f"part{p}", mocap=True)
            body.add_geom(name=f"part{p}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"part{p}",
                          rgba=list(style.object_rgba[p]), contype=0, conaffinity=0, group=0)
        for side, faces in hand_faces.items():
            # Rest vertices are placeholders (overwritten per frame); a well-spread cloud keeps
            # MuJoCo's mesh compiler (hull, inertia) happy for any topology.
            n = int(hand_num_verts[side])
            placeholder = np.random.default_rng(0).normal(0, 0.05, (n, 3))
            mesh = spec.add_mesh(name=f"hand_{side}", inertia=shell)
            mesh.uservert = placeholder.ravel().tolist()
            mesh.userface = np.asarray(faces, np.int64).ravel().tolist()
            spec.worldbody.add_geom(name=f"hand_{side}", type=mujoco.mjtGeom.mjGEOM_MESH,
                                    meshname=f"hand_{side}", rgba=list(style.skin_rgba),
                                    contype=0, conaffinity=0, group=_HAND_GROUP[side])
        cam = spec.worldbody.add_camera(name="ego")
        cam.resolution = [w, h]
        cam.sensor_size = [w * 1e-3, h * 1e-3]  # any sensor size: focal/principal are in pixels
        cam.focal_pixel = [float(K[0, 0]), float(K[1, 1])]
        # OpenCV's principal point is at the centre of pixel (cx, cy): continuous cx + 0.5;
        # MuJoCo's offset runs from the image centre with the opposite sign (checked by test).
        cam.principal_pixel = [w / 2 - (float(K[0, 2]) + 0.5), h / 2 - (float(K[1, 2]) + 0.5)]

        model = spec.compile()
        data = mujoco.MjData(model)
        renderer = mujoco.Renderer(model, height=h, width=w)

        hands = {}
        for side, faces in hand_faces.items():
            mid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, f"hand_{side}")
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"hand_{side}")
            nv = int(model.mesh_vertnum[mid])
            if nv != int(hand_num_verts[side]) or int(model.mesh_normalnum[mid]) != nv:
                raise ValueError(f"MuJoCo changed the {side} hand mesh ({nv} vertices, "
                                 f"{int(model.mesh_normalnum[mid])} normals, expected "
                                 f"{hand_num_verts[side]}); the mesh must have no repeated vertices")
            hands[side] = _HandSlot(mid, gid, int(model.mesh_vertadr[mid]),
                                    int(model.mesh_normaladr[mid]), nv, np.asarray(faces))
        part_mocap = [int(model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"part{p}")])
                      for p in range(len(part_verts))]
        object_geoms = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"part{p}")
                                 for p in range(len(part_verts))])
        return cls(model, data, renderer, part_mocap, object_geoms, hands)

    def render(self, part_transforms: np.ndarray, hand_verts: dict[str, np.ndarray | None],
               world2cam: np.ndarray) -> RenderOutput:
        """Render one frame.

        Args:
          part_transforms: (P,4,4) world ← template transform of each object part.
          hand_verts: side -> (V,3) world vertices, or None to hide that hand.
          world2cam: (4,4) OpenCV world-to-camera transform.

        Returns:
          RenderOutput with the RGB image and the segmentation labels.
        """
        import mujoco

        m, d = self.model, self.data
        for p, mocap in enumerate(self.part_mocap):
            tf = part_transforms[p]
            d.mocap_pos[mocap] = tf[:3, 3]
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, np.ascontiguousarray(tf[:3, :3]).ravel())
            d.mocap_quat[mocap] = quat
        m.cam_pos[0], m.cam_quat[0] = _cv_to_mj_quat(np.asarray(world2cam, np.float64))
        mujoco.mj_forward(m, d)

        option = mujoco.MjvOption()
        for side, slot in self.hands.items():
            verts = hand_verts.get(side)
            option.geomgroup[_HAND_GROUP[side]] = verts is not None
            if verts is None:
                continue
            # Vertices are stored in the geom frame MuJoCo chose when compiling the mesh.
            pos, rot = d.geom_xpos[slot.geom_id], d.geom_xmat[slot.geom_id].reshape(3, 3)
            local = (np.asarray(verts, np.float64) - pos) @ rot
            m.mesh_vert[slot.vert_adr:slot.vert_adr + slot.num_verts] = local
            m.mesh_normal[slot.normal_adr:slot.normal_adr + slot.num_verts] = vertex_normals(local, slot.faces)
            mujoco.mjr_uploadMesh(m, self.renderer._mjr_context, slot.mesh_id)

        r = self.renderer
        r.update_scene(d, camera="ego", scene_option=option)
        rgb = r.render().copy()
        r.enable_segmentation_rendering()
        r.update_scene(d, camera="ego", scene_option=option)
        seg = r.render()
        r.disable_segmentation_rendering()
        labels = np.zeros(seg.shape[:2], np.uint8)
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        labels[is_geom & np.isin(seg[..., 0], self.object_geoms)] = OBJECT
        for side, slot in self.hands.items():
            labels[is_geom & (seg[..., 0] == slot.geom_id)] = _HAND_LABEL[side]
        return RenderOutput(rgb=rgb, labels=labels)

    def close(self) -> None:
        """Release the GL context."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def split_parts(verts: np.ndarray, faces: np.ndarray, face_parts: np.ndarray,
                num_parts: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Split an object mesh into per-part meshes (vertices re-indexed per part).

    Args:
      verts: (V,3) template vertices.
      faces: (T,3) faces.
      face_parts: (T,) part id of each face.
      num_parts: number of parts P.

    Returns:
      (part_verts, part_faces): lists of length P.
    """
    pv, pf = [], []
    for p in range(num_parts):
        f = faces[face_parts == p]
        used, inverse = np.unique(f.ravel(), return_inverse=True)
        pv.append(verts[used])
        pf.append(inverse.reshape(-1, 3))
    return pv, pf
