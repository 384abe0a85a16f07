"""Camera geometry and the MuJoCo renderer: masks and projections agree to the pixel."""

import numpy as np
import pytest
from PIL import Image, ImageDraw
from scipy.ndimage import distance_transform_edt

from egophi.sim.core.camera import intrinsics, look_at, project, scale_intrinsics, transform_points

IOU_MIN = 0.90  # rendered mask vs rasterized projected triangles
MEDIAN_PX = 2.0  # projected vertex to its rendered silhouette


def coverage(uv: np.ndarray, faces: np.ndarray, size: tuple[int, int], ss: int = 4) -> np.ndarray:
    """(H,W) fraction of each pixel covered by the projected triangles (4×4 supersampled).

    Pixel (u, v) is the square [u − ½, u + ½] × [v − ½, v + ½] (OpenCV pixel centres).
    """
    img = Image.new("L", (size[0] * ss, size[1] * ss), 0)
    draw = ImageDraw.Draw(img)
    for tri in (uv[faces] + 0.5) * ss - 0.5:
        draw.polygon([tuple(p) for p in tri], fill=255)
    a = np.asarray(img, np.float64).reshape(size[1], ss, size[0], ss).mean(axis=(1, 3))
    return a / 255.0


def rasterize(uv: np.ndarray, faces: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H,W) bool: pixels at least half covered by the projected triangles."""
    return coverage(uv, faces, size) >= 0.5


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


# ----------------------------------------------------------------------------- camera


def test_look_at_is_opencv():
    w2c = look_at([0.0, -1.0, 0.0], [0.0, 0.0, 0.0])  # looking along +y, z up
    rot = w2c[:3, :3]
    np.testing.assert_allclose(rot[0], [1, 0, 0], atol=1e-12)  # image right = +x
    np.testing.assert_allclose(rot[1], [0, 0, -1], atol=1e-12)  # image down = −z
    np.testing.assert_allclose(rot[2], [0, 1, 0], atol=1e-12)  # forward = +y
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(transform_points(w2c, np.zeros((1, 3))), [[0, 0, 1]], atol=1e-12)


def test_project_and_scale_intrinsics():
    K = intrinsics((200, 100), focal=150.0)
    assert K[0, 2] == pytest.approx(99.5) and K[1, 2] == pytest.approx(49.5)
    uv = project(np.array([[0.0, 0.0, 2.0], [0.2, -0.1, 1.0]]), K)
    np.testing.assert_allclose(uv, [[99.5, 49.5], [129.5, 34.5]])
    K2 = scale_intrinsics(K, (200, 100), (400, 200))
    # The same ray lands on the same continuous image position (pixel-centre convention).
    uv2 = project(np.array([[0.2, -0.1, 1.0]]), K2)
    np.testing.assert_allclose((uv2 + 0.5) / 2, (uv[1:] + 0.5), atol=1e-12)


# ----------------------------------------------------------------------------- renderer


@pytest.fixture(scope="module")
def scene():
    from egophi.sim.hands.load import load_hand
    from egophi.sim.objects.load import load_object
    from egophi.sim.synth.render import FrameRenderer, random_style, split_parts

    obj = load_object("box_lid")
    hand = load_hand("builtin", "right")
    # Non-square image and an off-centre principal point exercise the intrinsics mapping.
    size = (200, 150)
    K = intrinsics(size, focal=170.0, principal=(92.3, 80.6))
    pv, pf = split_parts(obj.verts, obj.faces, obj.face_parts, obj.num_parts)
    style = random_style(np.random.default_rng(3), obj.num_parts)
    r = FrameRenderer.create(pv, pf, {"right": hand.faces}, {"right": hand.num_verts}, K, size, style)
    yield obj, hand, K, size, r
    r.close()


def _pose(obj):
    arti, rot, trans = np.array([0.7]), np.array([[0.0, 0.0, 0.4]]), np.array([[0.01, -0.02, 0.0]])
    return obj.pose(arti, rot, trans)[0], obj.part_transforms(arti, rot, trans)[0]


def _hand_verts(hand, offset):
    go = np.array([[0.3, -1.2, 0.5]])
    return hand.forward(go, np.zeros((1, 45)), transl=np.asarray(offset)[None]).vertices[0]


def test_object_mask_matches_projection(scene):
    obj, hand, K, size, r = scene
    verts, tf = _pose(obj)
    w2c = look_at([0.05, -0.28, 0.3], [0.0, 0.0, 0.04], roll=0.1)
    out = r.render(tf, {"right": None}, w2c)
    assert out.rgb.shape == (size[1], size[0], 3) and out.labels.shape == (size[1], size[0])
    assert out.rgb.std() > 10  # not blank
    uv = project(transform_points(w2c, verts), K)
    raster = rasterize(uv, obj.faces, size)
    assert raster.sum() > 500
    assert iou(out.object_mask, raster) >= IOU_MIN
    # Every projected object vertex lies on (or within 2 px of) the rendered object.
    dist = distance_transform_edt(~out.object_mask)
    px = np.clip(np.round(uv).astype(int), 0, [size[0] - 1, size[1] - 1])
    d = dist[px[:, 1], px[:, 0]]
    assert np.median(d) <= MEDIAN_PX and np.percentile(d, 95) <= 2.5


def test_hand_vertices_update_and_land_on_pixels(scene):
    """Per-frame vertex upload: the hand silhouette follows the new vertices exactly."""
    from egophi.sim.synth.render import RIGHT

    obj, hand, K, size, r = scene
    _, tf = _pose(obj)
    far = np.eye(4)[None].repeat(obj.num_parts, 0)
    far[:, 2, 3] = -5.0  # object out of view
    # Well above the table plane, which would hide whatever dips below z = 0.
    w2c = look_at([0.0, -0.35, 0.45], [0.0, 0.0, 0.2])
    centres = []
    for offset in ([0.0, 0.0, 0.25], [0.06, 0.03, 0.27]):
        verts = _hand_verts(hand, offset)
        out = r.render(far, {"right": verts}, w2c)
        mask = out.labels == RIGHT
        uv = project(transform_points(w2c, verts), K)
        raster = rasterize(uv, hand.faces, size)
        assert iou(mask, raster) >= IOU_MIN
        dist = distance_transform_edt(~mask)
        px = np.clip(np.round(uv).astype(int), 0, [size[0] - 1, size[1] - 1])
        assert np.median(dist[px[:, 1], px[:, 0]]) <= MEDIAN_PX
        ys, xs = np.nonzero(mask)
        centres.append((xs.mean(), ys.mean()))
        # Silhouette centroid within a third of a pixel of the exact coverage centroid: no
        # half-pixel offset between OpenCV's K and MuJoCo's camera.
        cov = coverage(uv, hand.faces, size)
        yy, xx = np.mgrid[: size[1], : size[0]]
        assert abs(xs.mean() - (cov * xx).sum() / cov.sum()) < 0.35
        assert abs(ys.mean() - (cov * yy).sum() / cov.sum()) < 0.35
    assert np.hypot(*np.subtract(centres[0], centres[1])) > 10  # the hand really moved


def test_hidden_hand_and_occlusion_labels(scene):
    from egophi.sim.synth.render import OBJECT, RIGHT

    obj, hand, K, size, r = scene
    verts, tf = _pose(obj)
    w2c = look_at([0.05, -0.28, 0.3], [0.0, 0.0, 0.04])
    hidden = r.render(tf, {"right": None}, w2c)
    assert not (hidden.labels == RIGHT).any()
    # A hand between the camera and the object hides part of it.
    eye = -w2c[:3, :3].T @ w2c[:3, 3]
    front = _hand_verts(hand, np.zeros(3))
    front = front - front.mean(0) + 0.5 * (eye + np.array([0.0, 0.0, 0.04]))
    shown = r.render(tf, {"right": front}, w2c)
    assert (shown.labels == RIGHT).sum() > 100
    assert (shown.labels == OBJECT).sum() < (hidden.labels == OBJECT).sum()
