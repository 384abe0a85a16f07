"""Egocentric camera: OpenCV intrinsics, head-mounted placement and projection.

Frames follow DESIGN.md ("Units and frames"): the camera frame is OpenCV's (x right, y down,
z forward) and `K` is 3×3 in pixels of `image_size = (W, H)`, with pixel (u, v) = (0, 0) at the
*centre* of the top-left pixel. `world2cam` is the 4×4 rigid transform taking world points to
camera points, `x_cam = world2cam[:3, :3] @ x_world + world2cam[:3, 3]`.

The world frame of `egophi-sim synth` has +z up and the table top at z = 0. A head-mounted camera
(ARCTIC's egocentric rig, EgoPHI's real capture with a head-worn webcam) sits behind and above
the hands, looking down at the object: `sample_egocentric_camera` draws such a pose from ranges.

Pure numpy; no file I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Default horizontal field of view of the synthetic egocentric camera, degrees. Head-worn
# cameras are wide (EgoPHI's capture used a 78° diagonal webcam); 65° horizontal keeps the
# hands and the object large in a 224×224 crop.
DEFAULT_HFOV_DEG = 65.0


def intrinsics(image_size: tuple[int, int], focal: float | None = None,
               principal: tuple[float, float] | None = None,
               hfov_deg: float = DEFAULT_HFOV_DEG) -> np.ndarray:
    """OpenCV intrinsics for an image of `image_size` pixels.

    Args:
      image_size: (W, H) in pixels.
      focal: focal length in pixels (fx = fy); by default from `hfov_deg`.
      principal: (cx, cy) in pixels; by default the image centre ((W − 1)/2, (H − 1)/2).
      hfov_deg: horizontal field of view in degrees, used when `focal` is None.

    Returns:
      K: (3,3) float64.

    Raises:
      ValueError: non-positive size or focal length.
    """
    w, h = (int(image_size[0]), int(image_size[1]))
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size must be positive, got {image_size}")
    if focal is None:
        focal = 0.5 * w / math.tan(math.radians(hfov_deg) / 2)
    if not focal > 0:
        raise ValueError(f"focal length must be positive, got {focal}")
    cx, cy = ((w - 1) / 2, (h - 1) / 2) if principal is None else principal
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of the same camera for a resized image (pixel-centre convention kept).

    Args:
      K: (3,3) intrinsics for `from_size` (W, H).
      from_size: original (W, H).
      to_size: new (W, H).

    Returns:
      (3,3) intrinsics for `to_size`.
    """
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    out = np.array(K, dtype=np.float64).copy()
    out[0, :2] *= sx  # fx and the skew
    out[1, :2] *= sy
    # Pixel centres: u' + 0.5 = s (u + 0.5).
    out[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    out[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0),
            roll: float = 0.0) -> np.ndarray:
    """World-to-camera transform of an OpenCV camera at `eye` looking at `target`.

    Args:
      eye: (3,) camera centre, world.
      target: (3,) point on the optical axis, world.
      up: (3,) world direction that appears up in the image (−y of the camera).
      roll: rotation about the optical axis, radians (positive turns the image clockwise).

    Returns:
      world2cam: (4,4) float64.

    Raises:
      ValueError: `eye == target` or the view direction parallel to `up`.
    """
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("camera eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))  # right = forward × up
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("view direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    rot = np.stack([x, y, z])  # rows: camera axes in world coordinates
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ eye
    return out


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) or per-frame (F,4,4) rigid transform to points (..., N, 3)."""
    transform = np.asarray(transform)
    rot = transform[..., :3, :3]
    trans = transform[..., None, :3, 3]
    return np.einsum("...ij,...nj->...ni", rot, points) + trans


def project(points_cam: np.ndarray, K: np.ndarray, min_depth: float | None = None) -> np.ndarray:
    """Pinhole projection of camera-frame points to pixels.

    Args:
      points_cam: (..., N, 3) camera-frame points (z > 0 in front of the camera).
      K: (3,3) intrinsics.
      min_depth: if given, the homogeneous divisor is clamped to at least this (m), `K p /
        max(z, min_depth)`: points at or behind the camera land far off the image instead of
        giving non-finite values (points in front of it are unchanged, bitwise).

    Returns:
      (..., N, 2) pixel coordinates (u, v); without `min_depth`, points at z ≤ 0 give non-finite
      values.
    """
    points_cam = np.asarray(points_cam)
    K = np.asarray(K)
    z = points_cam[..., 2:3]
    if min_depth is not None:
        w = np.maximum(z, min_depth)
        return (points_cam[..., :2] / w) @ K[:2, :2].T + K[:2, 2] * (z / w)  # z / w = 1 if z = w
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = points_cam[..., :2] / z
    return xy @ K[:2, :2].T + K[:2, 2]


@dataclass(frozen=True)
class EgoCameraRanges:
    """Ranges of the head-mounted camera pose relative to the object (uniform draws).

    Attributes:
      distance: (2,) metres from the look-at point to the camera centre.
      elevation_deg: (2,) degrees of the viewing ray above the table plane.
      azimuth_jitter_deg: (2,) degrees around the person's facing direction.
      target_jitter: metres of uniform jitter of the look-at point (each axis, ±).
      roll_deg: (2,) degrees of head roll.
    """

    distance: tuple[float, float] = (0.3, 0.45)
    elevation_deg: tuple[float, float] = (40.0, 65.0)
    azimuth_jitter_deg: tuple[float, float] = (-20.0, 20.0)
    target_jitter: float = 0.02
    roll_deg: tuple[float, float] = (-8.0, 8.0)


def sample_egocentric_camera(rng: np.random.Generator, target: np.ndarray, facing: float,
                             ranges: EgoCameraRanges = EgoCameraRanges(),
                             extra_distance: float = 0.0) -> np.ndarray:
    """Draw a head-mounted camera pose behind and above the hands, looking at `target`.

    The person faces direction `facing` (radians in the table plane, from +x): the camera sits
    on the person's side of the object, raised, so hands reaching for the object point away
    from it, as in egocentric captures.

    Args:
      rng: random generator.
      target: (3,) world point to look at (object centre or the midpoint of object and hands).
      facing: azimuth of the person's gaze in the table plane, radians.
      ranges: pose ranges.
      extra_distance: metres added to the drawn distance (large objects).

    Returns:
      world2cam: (4,4) float64.
    """
    dist = rng.uniform(*ranges.distance) + extra_distance
    elev = math.radians(rng.uniform(*ranges.elevation_deg))
    azim = facing + math.pi + math.radians(rng.uniform(*ranges.azimuth_jitter_deg))
    look = np.asarray(target, np.float64) + rng.uniform(-1, 1, 3) * ranges.target_jitter
    eye = look + dist * np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim),
                                  math.sin(elev)])
    return look_at(eye, look, roll=math.radians(rng.uniform(*ranges.roll_deg)))
