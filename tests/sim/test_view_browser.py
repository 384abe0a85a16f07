"""`egophi-sim view` in a real browser: headless Chromium (Debian's package) driven by
Playwright. Skips, with the reason, where Chromium, Playwright or the `view` extra is missing.

The picture is checked, not the DOM: the 3D canvas is not blank, a frame whose labels have
in-contact vertices shows the contact red, a frame without contacts shows none, and moving the
frame slider changes the picture.
"""

from __future__ import annotations

import io
import os
import shutil
import time

import numpy as np
import pytest

from tests.sim.view_server import free_port, running_viewer

pytest.importorskip("viser", reason="the 'view' extra (viser) is not installed")
sync_api = pytest.importorskip("playwright.sync_api",
                               reason="playwright is not installed (pip install playwright)")

CHROMIUM = next((p for p in (os.environ.get("EGOPHI_CHROMIUM"), shutil.which("chromium"),
                             shutil.which("chromium-browser")) if p), None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH "
                                "(Debian: apt-get install -y chromium)")
VIEWPORT = (960, 600)  # small: software WebGL takes seconds per screenshot on a CI machine
PANEL = 340  # px: the GUI panel covers the right side; the scene's pixels are left of it


def contact_red(rgb: np.ndarray) -> np.ndarray:
    """Pixels of the contact colour (217, 26, 26) under any shading: strongly red, little else."""
    r, g, b = (rgb[..., k].astype(int) for k in range(3))
    return (r > 90) & (g < 0.35 * r) & (b < 0.35 * r)


def object_grey(rgb: np.ndarray) -> np.ndarray:
    """Pixels of the object's base grey (190, 190, 190), shaded: bright and colourless."""
    r, g, b = (rgb[..., k].astype(int) for k in range(3))
    return (r > 60) & (r < 235) & (np.abs(r - g) < 12) & (np.abs(r - b) < 12)


def scene_pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    return img[:, : img.shape[1] - PANEL]


def frames_by_contact(dataset, seq: str) -> tuple[int, int]:
    """(a frame with the most in-contact vertices, a frame with none) of a sequence."""
    from egophi.sim.formats.labels import read_labels

    lab = read_labels(dataset / "labels" / f"{seq}.npz")
    counts = (lab.left_contact.sum(1) + lab.right_contact.sum(1) + lab.object_contact.sum(1))
    none = np.flatnonzero(counts == 0)
    assert counts.max() > 0 and len(none), f"fixture needs frames with and without contact: {counts}"
    return int(np.argmax(counts)), int(none[0])


def wait_picture(page, predicate, timeout: float = 30.0, settle: float = 0.5):
    """Screenshots until `predicate(pixels)` holds (bounded); returns the last pixels."""
    deadline = time.perf_counter() + timeout
    while True:
        time.sleep(settle)
        px = scene_pixels(page.screenshot())
        if predicate(px) or time.perf_counter() > deadline:
            return px


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--use-angle=swiftshader",
                                    "--enable-unsafe-swiftshader"])
        try:
            yield b
        finally:
            b.close()


def test_viewer_draws_contacts_and_follows_the_slider(synthetic_dataset, browser, tmp_path):
    data = synthetic_dataset(num_sequences=2, num_frames=8)
    touching, clear = frames_by_contact(data, "seq00")
    with running_viewer([str(data), "--sequence", "seq00", "--frame", str(touching),
                         "--port", str(free_port())]) as viewer:
        assert viewer.url.startswith("http://127.0.0.1:")
        page = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
        page.set_default_timeout(30_000)
        page.goto(viewer.url)
        page.wait_for_selector("canvas")
        # The camera image (its discs are coloured) is hidden so that only the meshes can be red.
        page.get_by_label("camera + image").uncheck()
        page.get_by_label("follow the object").check()  # the fixture's object jumps between frames
        first = wait_picture(page, lambda px: contact_red(px).sum() > 20)
        (tmp_path / "touching.png").write_bytes(page.screenshot())
        # Not blank: many distinct colours and a spread of intensities in the scene area.
        assert len(np.unique(first.reshape(-1, 3), axis=0)) > 50, "the canvas is blank"
        assert first.std() > 5.0, "the canvas is blank"
        red = int(contact_red(first).sum())
        assert red > 20, f"frame {touching} has in-contact vertices but {red} contact-red pixels"

        # Move the frame slider to a frame without contact: the picture changes, red is gone.
        slider = page.get_by_role("slider").first
        slider.focus()
        steps = clear - touching
        for _ in range(abs(steps)):
            slider.press("ArrowRight" if steps > 0 else "ArrowLeft")
        grey = object_grey(first).sum()
        # wait for the new frame drawn whole: the old meshes go before the new ones arrive, so
        # a picture without red can also be one without the object
        moved = wait_picture(page, lambda px: contact_red(px).sum() < 0.1 * red
                             and object_grey(px).sum() > 0.5 * grey)
        (tmp_path / "clear.png").write_bytes(page.screenshot())
        assert np.abs(moved.astype(int) - first.astype(int)).sum(-1).astype(bool).mean() > 0.002, \
            "moving the frame slider did not change the picture"
        assert object_grey(moved).sum() > 0.5 * object_grey(first).sum() > 0, \
            "the object left the view: the contact check below would prove nothing"
        assert contact_red(moved).sum() < 0.1 * red, (
            f"frame {clear} has no in-contact vertex but {int(contact_red(moved).sum())} "
            f"contact-red pixels remain (frame {touching}: {red})")
        page.close()
        rc, err = viewer.interrupt()
    assert rc == 130, err
    assert err.strip().splitlines() == [
        "egophi-sim: interrupted: the viewer stopped (it writes nothing)"], err
