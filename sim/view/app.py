"""The local web viewer: a viser server drawing one frame at a time from a `ViewSource`.

Scene: both hands and the object posed per frame (articulation included), vertex colours by
contact, force magnitude or signed distance (`colors`), force arrows (hand forces, object
reactions, equilibrium normal / tangential parts and the support's), the egocentric camera
frustum with the frame's image, and, for `egophi-learn view`, the prediction beside the labels
(or over them, the true object drawn as a wireframe). GUI: sequence, frame slider, play /
pause at the sequence's fps, colour mode with its colour bar (range and unit), force source
and arrows with their stated scale, per-frame text (label law, sums, equilibrium status,
prediction metrics). Frames are drawn on demand: nothing is precomputed for the sequence.
"""

from __future__ import annotations

import contextlib
import errno
import io
import logging
import math
import socket
import threading
import time
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.view import colors as C
from egophi.sim.view.colors import arrows_of
from egophi.sim.view.glb import glb_bytes
from egophi.sim.view.source import Frame, SequenceData, ViewSource

log = logging.getLogger(__name__)

EXTRA_HINT = "the viewer needs the optional extra 'view': pip install 'egophi[view]'"
IMAGE_MAX_SIDE = 320       # px of the image shown on the camera frustum
ARROW_MM = 30.0            # default: the largest force of the sequence is drawn this long


def require(module: str):
    """Import an optional dependency of the viewer, or raise the one-line hint naming the extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and e.name.split(".")[0] == module.split(".")[0]:
            raise InputError(f"{EXTRA_HINT} (missing module {module!r})") from None
        raise


def check_port_free(host: str, port: int) -> None:
    """InputError naming the port when something already listens there (viser itself would
    silently move to the next free port, and the printed URL would not be the one asked for)."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # As the server will: a port left in TIME_WAIT by a stopped viewer is free.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno in (errno.EADDRINUSE, errno.EACCES):
                raise InputError(f"port {port} on {host} is already in use (pick another with "
                                 "--port)") from None
            raise InputError(f"cannot listen on {host}:{port} ({e.strerror})") from None


def look_from(frame: Frame, up: np.ndarray, lo: np.ndarray, hi: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target) of the initial view of a sequence whose geometry spans the box [lo, hi]:
    from the egocentric camera's side, a little to its right and above (so that its frustum
    and image do not hide the hands), far enough to frame the whole motion."""
    target = 0.5 * (lo + hi)
    distance = 1.3 * max(float((hi - lo).max()), 0.05)
    if frame.cam2world is not None:
        back = frame.cam2world[:3, 3] - target
        n = np.linalg.norm(back)
        back = back / n if n > 1e-6 else -frame.cam2world[:3, 2]
        d = back + 0.8 * frame.cam2world[:3, 0] + 0.6 * up
        distance = max(distance, 0.6 * n)  # the egocentric image in view
    else:
        side = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
        d = side + 0.7 * up
    return target + d / np.linalg.norm(d) * distance, target


def frame_bounds(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of the meshes of one frame."""
    pts = np.concatenate([m.verts for m in frame.meshes.values() if len(m.verts)])
    return pts.min(0).astype(np.float64), pts.max(0).astype(np.float64)


def object_centre(frame: Frame) -> np.ndarray:
    v = frame.meshes["object"].verts
    return 0.5 * (v.min(0) + v.max(0)).astype(np.float64) if len(v) else np.zeros(3)


def frustum_pose(cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a camera-to-world transform."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(cam2world[:3, :3]).as_quat()  # xyzw
    return np.array([q[3], q[0], q[1], q[2]]), cam2world[:3, 3]


def _rgb_image(path: Path | None) -> np.ndarray | None:
    if path is None:
        return None
    from PIL import Image

    try:
        img = Image.open(path).convert("RGB")
    except OSError as e:
        log.warning("%s: unreadable image (%s)", path, e)
        return None
    img.thumbnail((IMAGE_MAX_SIDE, IMAGE_MAX_SIDE))
    return np.asarray(img)


class Viewer:
    """The viser app. `start()` binds and returns the URL; `serve()` blocks until Ctrl-C."""

    def __init__(self, source: ViewSource, *, host: str = "127.0.0.1", port: int = 8080,
                 sequence: str | None = None, frame: int = 0, color: str = "contact",
                 layout: str = "side", title: str = "egophi view", forces: str = "penalty",
                 arrow_scale: float | None = None):
        self.source, self.host, self.port = source, host, port
        self.start_name = sequence or source.names[0]
        self.start_frame, self.start_color, self.layout_default = frame, color, layout
        self.title, self.start_forces, self.arrow_scale = title, forces, arrow_scale
        self.server = None
        self.data: SequenceData | None = None
        self._lock = threading.RLock()
        self._playing = threading.Event()
        self._stop = threading.Event()
        self._drawn = 0
        self.first_frame_seconds: float | None = None
        self._t0 = time.perf_counter()
        self._up = np.array([0.0, 0.0, 1.0])
        self._eye_target = None
        self._followed = None
        self._views: dict = {}  # client id -> (position, look_at) this server last set

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self) -> str:
        viser = require("viser")
        check_port_free(self.host, self.port)
        self.data = self.source.load(self.start_name)  # bad input fails before the server starts
        if self.start_forces == "equilibrium" and not self.data.has_equilibrium:
            raise InputError("no equilibrium labels in this sequence (run egophi-sim balance)",
                             self.start_name)
        if not 0 <= self.start_frame < self.data.num_frames:
            raise InputError(f"frame {self.start_frame} out of range (sequence has "
                             f"{self.data.num_frames} frames)", self.start_name)
        with contextlib.redirect_stdout(io.StringIO()):  # its banner; we print one URL line
            self.server = viser.ViserServer(host=self.host, port=self.port, label=self.title,
                                            verbose=False)
        if self.server.get_port() != self.port and self.port != 0:
            self.stop()
            raise InputError(f"port {self.port} on {self.host} is already in use")
        self.port = self.server.get_port()
        self._build_gui()
        self._set_sequence(self.start_name, self.start_frame)
        self.server.on_client_connect(self._on_connect)
        threading.Thread(target=self._player, name="egophi-view-play", daemon=True).start()
        return f"http://{self.host}:{self.port}"

    def serve(self) -> None:
        """Block until Ctrl-C (KeyboardInterrupt propagates after a clean stop)."""
        try:
            while not self._stop.is_set():
                time.sleep(0.2)
        finally:
            self.stop()

    def stop(self) -> None:
        self._stop.set()
        self._playing.clear()
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):  # viser prints "Server stopped"
                self.server.stop()
            self.server = None

    # ---- GUI -------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="medium", dark_mode=False, show_logo=False)
        names = self.source.names
        self.g_seq = gui.add_dropdown("sequence", tuple(names), initial_value=self.start_name)
        self.g_frame = gui.add_slider("frame", min=0, max=max(self.data.num_frames - 1, 1),
                                      step=1, initial_value=self.start_frame)
        self.g_play = gui.add_button("play")
        self.g_fps = gui.add_number("fps", initial_value=self.data.fps, min=0.5, max=240.0, step=0.5)
        self.g_color = gui.add_dropdown("colour by", C.MODES, initial_value=self.start_color)
        self.g_bar = gui.add_image(C.colorbar_rgb(C.contact_scale()), label="colour bar",
                                   format="png")
        self.g_bar_text = gui.add_markdown("")
        with gui.add_folder("forces"):
            self.g_forces = gui.add_dropdown("forces", ("penalty", "equilibrium"),
                                             initial_value=self.start_forces)
            self.g_arrow_hand = gui.add_checkbox("hand forces", initial_value=True)
            self.g_arrow_obj = gui.add_checkbox("object reactions", initial_value=False)
            self.g_arrow_n = gui.add_checkbox("equilibrium normal", initial_value=True)
            self.g_arrow_t = gui.add_checkbox("equilibrium tangential", initial_value=True)
            self.g_arrow_s = gui.add_checkbox("support", initial_value=False)
            self.g_scale = gui.add_number("arrow mm per N", initial_value=1.0, min=0.0,
                                          step=0.0001)
            self.g_scale_text = gui.add_markdown("")
        with gui.add_folder("view"):
            self.g_camera = gui.add_checkbox("camera + image", initial_value=True)
            self.g_follow = gui.add_checkbox("follow the object", initial_value=False,
                                             hint="move the view with the object's centre")
            self.g_opacity = gui.add_slider("hand opacity", min=0.1, max=1.0, step=0.05,
                                            initial_value=0.6)
            self.g_threshold = gui.add_slider("contact threshold", min=0.05, max=0.95, step=0.05,
                                              initial_value=0.5)
            self.g_layout = gui.add_dropdown("prediction layout", ("side", "overlay"),
                                             initial_value=self.layout_default,
                                             visible=self.source.predictor is not None)
        self.g_text = gui.add_markdown("")

        self.g_seq.on_update(lambda _: self._set_sequence(self.g_seq.value, 0))
        self.g_follow.on_update(lambda _: self._views.clear())  # start from each client's view
        self.g_frame.on_update(lambda _: self.redraw())
        self.g_play.on_click(lambda _: self._toggle_play())
        for h in (self.g_color, self.g_forces, self.g_arrow_hand, self.g_arrow_obj, self.g_arrow_n,
                  self.g_arrow_t, self.g_arrow_s, self.g_scale, self.g_camera, self.g_threshold, self.g_opacity,
                  self.g_layout):
            h.on_update(lambda _: self.redraw())

    def _toggle_play(self) -> None:
        if self._playing.is_set():
            self._playing.clear()
            self.g_play.label = "play"
        else:
            self._playing.set()
            self.g_play.label = "pause"

    def _player(self) -> None:
        while not self._stop.is_set():
            if not self._playing.wait(0.2) or self.data is None:
                continue
            start = time.perf_counter()
            with self._lock:
                n = self.data.num_frames
                self.g_frame.value = (int(self.g_frame.value) + 1) % n  # on_update redraws
            time.sleep(max(0.0, 1.0 / max(float(self.g_fps.value), 0.5) - (time.perf_counter() - start)))

    def _set_sequence(self, name: str, frame: int) -> None:
        with self._lock:
            self.data = self.source.load(name)
            d = self.data
            self.g_frame.max = max(d.num_frames - 1, 1)
            self.g_frame.disabled = d.num_frames < 2
            self.g_frame.value = min(frame, d.num_frames - 1)
            self.g_fps.value = d.fps
            self.g_forces.disabled = not d.has_equilibrium
            for h in (self.g_arrow_n, self.g_arrow_t, self.g_arrow_s):
                h.disabled = not d.has_equilibrium
            if not d.has_equilibrium:
                self.g_forces.value = "penalty"
            top = d.max_force
            self.g_scale.value = (self.arrow_scale if self.arrow_scale is not None
                                  else round(ARROW_MM / top, 4) if top > 0 else 1.0)
            z_up = d.seq.world2cam is not None
            self._up = np.array([0.0, 0.0, 1.0]) if z_up else np.array([0.0, -1.0, 0.0])
            self.server.scene.set_up_direction("+z" if z_up else "-y")
            first = d.frame(self.g_frame.value)
            lo, hi = frame_bounds(first)
            if first.predicted and self.g_layout.value == "side":
                shift = self._pred_offset(first)
                lo, hi = np.minimum(lo, lo + shift), np.maximum(hi, hi + shift)
            self._eye_target = look_from(first, self._up, lo, hi)
            self._followed = object_centre(first)
            for client in self.server.get_clients().values():
                self._aim(client)
            self.redraw()

    def _on_connect(self, client) -> None:
        self._aim(client)

    def _aim(self, client) -> None:
        if self._eye_target is None:
            return
        eye, target = self._eye_target
        with client.atomic():
            client.camera.up_direction = tuple(float(x) for x in self._up)
            client.camera.position = tuple(float(x) for x in eye)
            client.camera.look_at = tuple(float(x) for x in target)
        self._views[client.client_id] = (np.asarray(eye, float), np.asarray(target, float))

    # ---- drawing ---------------------------------------------------------------------------
    def scale_for(self, mode: str) -> C.ColorScale:
        d = self.data
        if mode == "force":
            return C.force_scale(d.max_force)
        if mode == "distance":
            return C.distance_scale(d.delta)
        return C.contact_scale(float(self.g_threshold.value))

    def redraw(self) -> None:
        if self.server is None or self.data is None:
            return
        with self._lock:
            frame = self.data.frame(int(self.g_frame.value))
            mode = self.g_color.value
            scale = self.scale_for(mode)
            scene = self.server.scene
            overlay = bool(frame.predicted) and self.g_layout.value == "overlay"
            if overlay:  # the prediction on the true scene: the true object as a wireframe
                for name in ("left", "right", "object"):
                    self._hide(f"/labels/{name}")
            else:
                self._draw_meshes("/labels", frame.meshes, mode, scale, np.zeros(3))
            obj = frame.meshes["object"]
            scene.add_mesh_simple("/true_pose", obj.verts, obj.faces, color=(40, 40, 40),
                                  wireframe=True, visible=overlay)
            if frame.predicted:
                shift = np.zeros(3) if overlay else self._pred_offset(frame)
                self._draw_meshes("/prediction", frame.predicted, mode, scale, shift)
                top = frame.predicted["object"].verts.max(0) + shift
                scene.add_label("/prediction/title", "prediction",
                                position=tuple(float(x) for x in top))
            elif self.source.predictor is not None:
                self._hide("/prediction")
            self._draw_arrows(frame)
            self._draw_camera(frame)
            self._follow(frame)
            self._draw_panel(frame, scale)
            self._drawn += 1
            if self.first_frame_seconds is None:
                self.first_frame_seconds = time.perf_counter() - self._t0

    def _follow(self, frame: Frame) -> None:
        """With "follow the object", shift every client's view by the object centre's motion.
        The shift goes onto the view this server last set (read from the client only when
        following starts): a client's reported camera lags behind quick slider steps, and
        shifts added to a stale camera drift the object out of view."""
        centre = object_centre(frame)
        if self.g_follow.value and self._followed is not None:
            delta = centre - self._followed
            for cid, client in self.server.get_clients().items():
                pos, look = self._views.get(cid) or (np.asarray(client.camera.position, float),
                                                     np.asarray(client.camera.look_at, float))
                pos, look = pos + delta, look + delta
                with client.atomic():
                    client.camera.position = tuple(float(x) for x in pos)
                    client.camera.look_at = tuple(float(x) for x in look)
                self._views[cid] = (pos, look)
        self._followed = centre

    def _pred_offset(self, frame: Frame) -> np.ndarray:
        """Side-by-side shift of the prediction: 1.3 scene widths along the camera's x axis."""
        pts = np.concatenate([m.verts for m in frame.meshes.values() if len(m.verts)])
        width = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.1
        axis = frame.cam2world[:3, 0] if frame.cam2world is not None else np.array([1.0, 0, 0])
        return axis * 1.3 * width

    def _draw_meshes(self, root: str, meshes: dict, mode: str, scale, offset: np.ndarray) -> None:
        scene = self.server.scene
        thr = float(self.g_threshold.value)
        use_eq = self.g_forces.value == "equilibrium"
        for name in ("left", "right", "object"):
            m = meshes.get(name)
            if m is None or not len(m.verts):
                self._hide(f"{root}/{name}")
                continue
            force = m.force_eq if use_eq and m.force_eq is not None else m.force
            rgb = C.vertex_colors(mode, name, len(m.verts), contact=m.contact, force=force,
                                  dist=m.dist, scale=scale, threshold=thr)
            alpha = np.full((len(rgb), 1), 255, np.uint8)
            if name != "object":  # see-through hands, opaque where in contact (as in `show`)
                alpha[:] = round(255 * float(self.g_opacity.value))
                if m.contact is not None:
                    alpha[np.asarray(m.contact) > thr] = 255
            scene.add_glb(f"{root}/{name}", glb_bytes(m.verts + offset, m.faces,
                                                      np.concatenate([rgb, alpha], 1)))

    def _hide(self, name: str) -> None:
        self.server.scene.add_frame(name, show_axes=False, visible=False)

    def _draw_arrows(self, frame: Frame) -> None:
        scene = self.server.scene
        forces = self.g_forces.value
        mm_per_n = float(self.g_scale.value)
        wanted = {"hand": self.g_arrow_hand.value, "object": self.g_arrow_obj.value,
                  "eq_normal": self.g_arrow_n.value, "eq_tangent": self.g_arrow_t.value,
                  "support": self.g_arrow_s.value}
        arrows = arrows_of(frame.meshes, forces)
        extent = float(np.ptp(frame.meshes["object"].verts, axis=0).max())
        radius = max(extent, 0.02) * 0.004
        for kind, rgb in C.ARROW_RGB.items():
            seg = None
            if wanted[kind] and kind in arrows:
                seg = C.arrow_segments(*arrows[kind], metres_per_newton=mm_per_n / 1000.0)
            if seg is None or not len(seg):
                self._hide(f"/arrows/{kind}")
                continue
            scene.add_arrows(f"/arrows/{kind}", seg, np.asarray(rgb, np.uint8),
                             shaft_radius=radius, head_radius=2.5 * radius,
                             head_length=6 * radius)
        top = self.data.max_force
        self.g_scale_text.content = (
            f"arrow length: **{mm_per_n:.3g} mm per N** (1 cm = {10 / max(mm_per_n, 1e-12):.3g} N;"
            f" largest force of the sequence {top:.3g} N)")

    def _draw_camera(self, frame: Frame) -> None:
        scene = self.server.scene
        if not self.g_camera.value or frame.cam2world is None or frame.K is None:
            self._hide("/camera")
            return
        K = frame.K
        W, H = frame.image_size or (2 * K[0, 2], 2 * K[1, 2])
        fov = 2 * math.atan2(0.5 * H, K[1, 1])
        wxyz, pos = frustum_pose(frame.cam2world)
        obj = frame.meshes["object"].verts
        dist = float(np.linalg.norm(obj.mean(0) - pos)) if len(obj) else 0.3
        # viser normalises the frustum's volume: its depth is scale / cbrt(tan² (fov/2) aspect / 3).
        depth = 0.2 * dist
        scale = depth * (math.tan(fov / 2) ** 2 * (W / H) / 3.0) ** (1 / 3)
        scene.add_camera_frustum("/camera", fov=fov, aspect=W / H, scale=scale,
                                 image=_rgb_image(frame.image_path), wxyz=wxyz, position=pos,
                                 color=(60, 60, 60), thickness=0.002 * dist)

    def _draw_panel(self, frame: Frame, scale: C.ColorScale) -> None:
        self.g_bar.image = C.colorbar_rgb(scale)
        if scale.mode == "contact":
            bar = (f"**contact**: base colour = no contact, red = in contact "
                   f"(value > {scale.hi * float(self.g_threshold.value):.2f})")
        else:
            bar = f"**{scale.label}**: {scale.lo:.3g} {scale.unit} (left) – {scale.hi:.3g} {scale.unit} (right); grey: none"
        self.g_bar_text.content = bar
        d = self.data
        lines = [f"**{d.name}**, frame {frame.index} / {d.num_frames - 1} "
                 f"({d.fps:g} fps), object `{d.seq.object}`"] + list(frame.text)
        self.g_text.content = "\n\n".join(lines)
