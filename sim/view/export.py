"""A recording of a sequence that opens without our code: rerun `.rrd` (`rerun FILE.rrd`).

Per frame, on the timelines `frame` (index) and `time` (seconds at the sequence's fps): the
hands and the object as meshes with per-vertex colours (one colour mode, `colors.MODES`),
force arrows with the viewer's arrow scale, the egocentric camera (pinhole + the frame's
image) where the dataset has one, and the frame's text (sums, label law, equilibrium status,
prediction metrics). Written to a temporary file and renamed.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from egophi.sim.view import colors as C
from egophi.sim.view.app import ARROW_MM, require
from egophi.sim.view.colors import arrows_of
from egophi.sim.view.glb import vertex_normals
from egophi.sim.view.source import SequenceData

log = logging.getLogger(__name__)

ENTITY = {"left": "world/left_hand", "right": "world/right_hand", "object": "world/object"}


def export_rrd(data: SequenceData, path: str | os.PathLike, *, color: str = "contact",
               forces: str = "penalty", mm_per_newton: float | None = None,
               threshold: float = 0.5, frames: range | None = None, progress: bool = True) -> Path:
    """Write `path` (.rrd) with every frame of `data` (or `frames`); returns the path.

    Args:
      data: the sequence (`source.ViewSource.load`).
      path: destination; its parent is created.
      color: vertex colour mode (`colors.MODES`).
      forces: "penalty" or "equilibrium" (label schema 2) arrows and force colours.
      mm_per_newton: arrow scale (default: the largest force of the sequence is 30 mm).
      threshold: contact value above which a vertex is drawn in contact.
      frames: frame indices (default all).
    """
    rr = require("rerun")
    from tqdm import tqdm

    from egophi.sim.core.fileio import atomic_path

    if color not in C.MODES:
        raise ValueError(f"unknown colour mode {color!r}")
    top = data.max_force
    mm = mm_per_newton if mm_per_newton is not None else (ARROW_MM / top if top > 0 else 1.0)
    scale = (C.force_scale(top) if color == "force" else C.distance_scale(data.delta)
             if color == "distance" else C.contact_scale(threshold))
    if forces == "equilibrium" and not data.has_equilibrium:
        from egophi.sim.core.errors import InputError

        raise InputError("no equilibrium labels in this sequence (run egophi-sim balance)",
                         data.name)
    use_eq = forces == "equilibrium"
    frames = frames if frames is not None else range(data.num_frames)
    path = Path(path)
    with atomic_path(path, suffix=".rrd") as tmp:
        rec = rr.RecordingStream(application_id="egophi_view", recording_id=data.name)
        rec.save(str(tmp))
        z_up = data.seq.world2cam is not None
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP if z_up else rr.ViewCoordinates.RDF,
                static=True)
        rec.log("legend", rr.TextDocument(
            f"# {data.name}\nobject `{data.seq.object}`, {data.fps:g} fps\n\n"
            f"vertex colours: **{scale.label}**"
            + (f", {scale.lo:.3g}–{scale.hi:.3g} {scale.unit} ({'plasma' if color == 'force' else 'blue–white–red'})"
               if color != "contact" else ", red = in contact")
            + f"\n\narrows: {mm:.3g} mm per N ({'equilibrium' if use_eq else 'penalty'} forces)",
            media_type="text/markdown"), static=True)
        for i in tqdm(frames, desc=f"export {data.name}", unit="frame",
                      disable=None if progress else True):
            frame = data.frame(i)
            rec.set_time("frame", sequence=i)
            rec.set_time("time", duration=i / data.fps)
            for name, entity in ENTITY.items():
                m = frame.meshes.get(name)
                if m is None or not len(m.verts):
                    rec.log(entity, rr.Clear(recursive=False))
                    continue
                force = m.force_eq if use_eq and m.force_eq is not None else m.force
                rgb = C.vertex_colors(color, name, len(m.verts), contact=m.contact, force=force,
                                      dist=m.dist, scale=scale, threshold=threshold)
                rec.log(entity, rr.Mesh3D(vertex_positions=m.verts, triangle_indices=m.faces,
                                          vertex_normals=vertex_normals(m.verts, m.faces),
                                          vertex_colors=rgb))
            for name, m in frame.predicted.items():
                force = m.force
                rgb = C.vertex_colors(color, name, len(m.verts), contact=m.contact, force=force,
                                      dist=m.dist, scale=scale, threshold=threshold)
                rec.log(f"prediction/{name}", rr.Mesh3D(vertex_positions=m.verts,
                                                        triangle_indices=m.faces,
                                                        vertex_colors=rgb))
            arrows = arrows_of(frame.meshes, "equilibrium" if use_eq else "penalty")
            for kind, rgb in C.ARROW_RGB.items():
                if kind not in arrows:
                    rec.log(f"world/arrows/{kind}", rr.Clear(recursive=False))
                    continue
                seg = C.arrow_segments(*arrows[kind], metres_per_newton=mm / 1000.0)
                rec.log(f"world/arrows/{kind}", rr.Arrows3D(origins=seg[:, 0],
                                                            vectors=seg[:, 1] - seg[:, 0],
                                                            colors=np.asarray(rgb, np.uint8)))
            if frame.cam2world is not None and frame.K is not None:
                W, H = frame.image_size or (2 * frame.K[0, 2], 2 * frame.K[1, 2])
                rec.log("world/camera", rr.Transform3D(translation=frame.cam2world[:3, 3],
                                                       mat3x3=frame.cam2world[:3, :3]))
                rec.log("world/camera", rr.Pinhole(image_from_camera=frame.K,
                                                   resolution=[float(W), float(H)]))
                if frame.image_path is not None:
                    rec.log("world/camera/image", rr.EncodedImage(path=frame.image_path))
            rec.log("panel", rr.TextDocument("\n\n".join(frame.text), media_type="text/markdown"))
        rec.flush()
        rec.disconnect()
    return path


def read_rrd_meshes(path: str | os.PathLike) -> dict[str, list]:
    """entity -> [(frame index, vertex colours (V,3) uint8), ...] in frame order: the mesh
    colours of a recording, read back with rerun's own reader (for tests and checks)."""
    require("rerun")
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        entity = chunk.entity_path.lstrip("/")
        if entity not in ENTITY.values() or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        cols = [n for n in batch.schema.names if n.endswith("vertex_colors")]
        if not cols or "frame" not in batch.schema.names:
            continue
        for f, cell in zip(batch.column("frame").to_pylist(), batch.column(cols[0]).to_pylist()):
            if cell is None:
                continue
            rgba = np.asarray(cell, np.uint32)  # packed 0xRRGGBBAA
            rgb = np.stack([(rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255], -1)
            out.setdefault(entity, []).append((int(f), rgb.astype(np.uint8)))
    return {k: sorted(v, key=lambda r: r[0]) for k, v in out.items()}
