"""Time to first frame of `egophi-sim view`, measured in a real browser (headless Chromium).

    python scripts/view_first_frame.py DATASET --sequence NAME [--repeats 3] [--shot PNG]

For each repeat: the browser is started first (its own start-up is not the viewer's), then
`egophi-sim view DATASET --sequence NAME` as a new process; reported are the seconds from
that process's start to (1) its URL line (data read, first frame posed, server up) and (2) the
first screenshot whose scene area is not blank (page loaded, meshes drawn). Needs Playwright
and Debian's chromium (`apt-get install -y chromium`).
"""

from __future__ import annotations

import argparse
import io
import platform
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _drawn(png: bytes) -> bool:
    """Meshes are on screen: > 2000 non-background pixels in the scene area (left of the GUI
    panel, below the browser's notices, above the axes gizmo)."""
    from PIL import Image

    px = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w = px.shape[:2]
    area = px[160: h - 80, 80: int(0.7 * w)]
    return int((area.sum(-1) < 700).sum()) > 2000


def measure(browser, dataset: str, sequence: str, shot: str | None) -> tuple[float, float]:
    port = _free_port()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "egophi.sim.cli", "view", dataset,
                             "--sequence", sequence, "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = None
        for line in proc.stdout:  # bounded by the viewer's own start-up
            m = re.search(r"viewer: (http://\S+)", line)
            if m:
                url = m.group(1)
                break
        if url is None:
            raise SystemExit(f"the viewer did not start: {proc.stderr.read()[-2000:]}")
        t_url = time.perf_counter() - t0
        page = browser.new_page(viewport={"width": 1400, "height": 800})
        page.goto(url, timeout=60_000)
        deadline = time.perf_counter() + 60
        while True:
            png = page.screenshot()
            if _drawn(png) or time.perf_counter() > deadline:
                break
            time.sleep(0.05)
        t_frame = time.perf_counter() - t0
        if shot:
            with open(shot, "wb") as fh:
                fh.write(png)
        page.close()
        return t_url, t_frame
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--sequence", required=True)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--shot", help="write the last first-frame screenshot here (PNG)")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args = p.parse_args()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, headless=True,
                                     args=["--no-sandbox", "--use-angle=swiftshader",
                                           "--enable-unsafe-swiftshader"])
        rows = [measure(browser, args.dataset, args.sequence, args.shot)
                for _ in range(args.repeats)]
        browser.close()
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"{args.dataset} {args.sequence}")
    for i, (a, b) in enumerate(rows):
        print(f"run {i + 1}: URL after {a:.2f} s, first frame in the browser after {b:.2f} s")
    print(f"median: URL {np.median([r[0] for r in rows]):.2f} s, first frame "
          f"{np.median([r[1] for r in rows]):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
