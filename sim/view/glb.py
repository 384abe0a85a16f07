"""Binary glTF (GLB) of one mesh with per-vertex colours: what the viewer sends per frame."""

from __future__ import annotations

import numpy as np


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V,3) float32 (+z for unused vertices)."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], fn)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(norm > 0, out / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0])
    return out.astype(np.float32)


def glb_bytes(verts: np.ndarray, faces: np.ndarray, rgba: np.ndarray) -> bytes:
    """A binary glTF 2.0 of one mesh: positions, smooth normals, per-vertex colours and a
    double-sided material, alpha-blended where some alpha is below 255.

    `rgba` (V,4) uint8 are sRGB colours, as in the colour bar; glTF's COLOR_0 is linear, so
    they are stored converted (float32), and the browser shows the intended colour."""
    import json
    import struct

    pos = np.ascontiguousarray(verts, np.float32)
    nrm = vertex_normals(pos, faces)
    c = np.asarray(rgba, np.float64) / 255.0
    lin = np.where(c[:, :3] <= 0.04045, c[:, :3] / 12.92, ((c[:, :3] + 0.055) / 1.055) ** 2.4)
    col = np.ascontiguousarray(np.concatenate([lin, c[:, 3:]], 1), np.float32)
    idx = np.ascontiguousarray(faces, np.uint32).reshape(-1)
    blobs, views, offset = [], [], 0
    for arr, target in ((idx, 34963), (pos, 34962), (nrm, 34962), (col, 34962)):
        b = arr.tobytes()
        b += b"\0" * (-len(b) % 4)
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": arr.nbytes, "target": target})
        blobs.append(b)
        offset += len(b)
    accessors = [
        {"bufferView": 0, "componentType": 5125, "count": int(idx.size), "type": "SCALAR"},
        {"bufferView": 1, "componentType": 5126, "count": len(pos), "type": "VEC3",
         "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
        {"bufferView": 2, "componentType": 5126, "count": len(pos), "type": "VEC3"},
        {"bufferView": 3, "componentType": 5126, "count": len(pos), "type": "VEC4"},
    ]
    opaque = bool(np.all(np.asarray(rgba)[:, 3] == 255))
    doc = {"asset": {"version": "2.0", "generator": "egophi view"}, "scene": 0,
           "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 1, "NORMAL": 2, "COLOR_0": 3},
                                       "indices": 0, "material": 0, "mode": 4}]}],
           "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1],
                                                   "metallicFactor": 0.0, "roughnessFactor": 0.85},
                          "alphaMode": "OPAQUE" if opaque else "BLEND", "doubleSided": True}],
           "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": offset}]}
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary = b"".join(blobs)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON") + js
            + struct.pack("<I4s", len(binary), b"BIN\0") + binary)
