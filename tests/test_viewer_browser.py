"""The viewer in a real browser: headless Debian Chromium driven by Playwright.

Two viewers are checked: ``layered-safety view --replay FILE`` as a subprocess (a recorded trial with an analytic
safety function, so the test knows which colours the heat map must put on screen), and a live synthetic trial
in-process (a MuJoCo trial: the GUI's Step button must advance it).

Not skipped in a normal run: ``make test`` installs Chromium first (``make browser``) and the dev extras bring
Playwright, so a missing browser fails. Only a run pinned to one device by ``LAYERED_SAFETY_TEST_DEVICE`` (e.g. on a
GPU machine that has neither) skips these tests when Chromium or Playwright is missing.
"""

import math
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from layered_safety.viewer import LAYERS, Frame, Obstacle, ReplayWriter, heatmap_rgba

from conftest import CHOSEN_BY_ENV, TEST_DEVICE

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1280, "height": 800}
SCREENSHOT_DIR = os.environ.get("LAYERED_SAFETY_SCREENSHOT_DIR")  # keep the screenshots there (e.g. for docs)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, log_path, timeout: float = 60.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the viewer exited early with {proc.returncode}: {log_path.read_text()}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise AssertionError(f"the viewer did not listen on port {port} within {timeout} s")


def replay_frames(n: int = 4):
    """A standing robot next to a disk obstacle: h is the signed distance to the disk (K = 4 slices)."""
    ny, nx, res, origin = 60, 60, 1.0 / 15.0, (-2.0, -2.0)
    xs, ys = origin[0] + (np.arange(nx) + 0.5) * res, origin[1] + (np.arange(ny) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    thetas = np.arange(4) * 2 * math.pi / 4
    frames = []
    for i in range(n):
        cx = 0.9 - 0.1 * i
        h = np.stack([np.hypot(X - cx, Y - 0.4) - 0.45 - 0.05 * math.cos(th) for th in thetas]).astype(np.float32)
        occ = (np.hypot(X - cx, Y - 0.4) <= 0.3).astype(np.float32)
        frames.append(Frame(t=0.1 * i, pose=(0.0, 0.0, 0.0), obstacles=(Obstacle("sphere", (cx, 0.4, 0.3), 0.3),),
                            grid_origin=origin, resolution=res, occupancy=occ, confidence=occ, h=h, thetas=thetas,
                            plan=np.c_[np.linspace(0, -0.5, 8), np.linspace(0, -0.3, 8), np.zeros(8)],
                            nominal=(0.4, 0.0, 0.0), predictive=(0.2, -0.2, 0.0), safe=(0.1, -0.3, 0.0),
                            h_value=float(h[0, 30, 30]), dhdt=-0.1, margin=0.02, certified=True,
                            timings={"mapping": 1e-3}, status="browser-test replay"))
    return frames


def palette_lut(colours: np.ndarray, tol: int = 10) -> np.ndarray:
    """A 64^3 look-up table (4 RGB levels per cell) true near any of ``colours`` (within ~tol per channel)."""
    lut = np.zeros((64, 64, 64), dtype=bool)
    q = colours.astype(int) // 4
    r = tol // 4 + 1
    for d0 in range(-r, r + 1):
        for d1 in range(-r, r + 1):
            for d2 in range(-r, r + 1):
                idx = np.clip(q + (d0, d1, d2), 0, 63)
                lut[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return lut


def fraction_in_palette(png: bytes, lut: np.ndarray) -> float:
    """Fraction of the scene's pixels (left of the GUI panel) whose colour is in ``lut``."""
    import imageio.v3 as iio

    img = iio.imread(png)[..., :3]
    scene = img[:, : int(0.7 * img.shape[1])].reshape(-1, 3).astype(int) // 4
    return float(lut[scene[:, 0], scene[:, 1], scene[:, 2]].mean())


def poll(fn, timeout: float = 30.0, interval: float = 0.5):
    """Call ``fn`` until it returns a truthy value or ``timeout`` passes; returns its last value."""
    deadline = time.time() + timeout
    while True:
        value = fn()
        if value or time.time() > deadline:
            return value
        time.sleep(interval)


def save(name: str, png: bytes, tmp_path) -> None:
    (tmp_path / name).write_bytes(png)
    if SCREENSHOT_DIR:
        os.makedirs(SCREENSHOT_DIR, exist_ok=True)
        with open(os.path.join(SCREENSHOT_DIR, name), "wb") as fh:
            fh.write(png)


@pytest.fixture(scope="module")
def browser():
    if CHOSEN_BY_ENV and not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing (a run pinned by LAYERED_SAFETY_TEST_DEVICE={TEST_DEVICE})")
    assert os.path.exists(CHROMIUM), f"{CHROMIUM} is missing: run `make browser` (apt-get install chromium)"
    if CHOSEN_BY_ENV:
        pytest.importorskip("playwright", reason=f"no Playwright (LAYERED_SAFETY_TEST_DEVICE={TEST_DEVICE})")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def test_replay_viewer_in_chromium(browser, tmp_path):
    frames = replay_frames()
    path = tmp_path / "trial.npz"
    with ReplayWriter(path, meta={"scenario": "browser-test", "mode": "multistage"}, h_slices="all") as log:
        for f in frames:
            log.add(f)
    # The colours the h plane must show: its first frame's slice nearest the heading, minus near-white ones
    # (the page background) and the shades the occupancy plane covers.
    f0 = frames[0]
    colours = heatmap_rgba(f0.h[f0.slice_index()], "h", h_max=float(np.abs(f0.h).max()))[..., :3].reshape(-1, 3)
    colours = colours[np.abs(colours.astype(int) - 255).max(axis=1) > 40]
    lut = palette_lut(np.unique(colours, axis=0))

    port = free_port()
    log_path = tmp_path / "viewer.log"
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "layered_safety.cli", "view", "--replay", str(path), "--port",
                             str(port), "--duration", "300"], stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_port(port, proc, log_path)
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(f"http://127.0.0.1:{port}/")

        def gui_number(label: str):
            """The number box of the GUI slider labelled ``label``."""
            row = page.get_by_text(label, exact=True).locator("xpath=ancestor::div[.//input[@type='text']][1]")
            return row.locator("input[type=text]").first

        page.get_by_role("button", name="Play").wait_for(timeout=30_000)
        for label in ["Play", "Pause", "Step", "Restart"]:
            assert page.get_by_role("button", name=label).count() == 1, label
        for text in ["Time (s)", "Scenario", "Mode", "Follow heading", "θ slice", *LAYERS, "Read-out", "∂h/∂t",
                     "constraint margin", "browser-test replay"]:
            assert page.get_by_text(text, exact=True).count() >= 1, text

        # The scene has loaded when the h heat map's colours cover a good part of it.
        shown = poll(lambda: fraction_in_palette(page.screenshot(), lut) > 0.03)
        png = page.screenshot()
        save("viewer_replay.png", png, tmp_path)
        before = fraction_in_palette(png, lut)
        assert shown and before > 0.03, f"h heat-map colours on {100 * before:.2f} % of the scene"

        # Toggling the layer in the browser removes exactly those colours.
        page.get_by_text("Safety function h", exact=True).click()
        after = poll(lambda: (v := fraction_in_palette(page.screenshot(), lut)) < 0.2 * before and v, timeout=15.0)
        after = fraction_in_palette(page.screenshot(), lut)
        print(f"h heat-map colours on {100 * before:.2f} % of the scene, {100 * after:.2f} % with the layer hidden")
        assert after < 0.2 * before, f"h colours on {100 * after:.2f} % after hiding the layer (before {100 * before:.2f} %)"

        # The time slider seeks (through its number box), the θ slider picks a slice and stops following the heading.
        gui_number("Time (s)").fill("0.1")
        gui_number("Time (s)").press("Enter")
        assert poll(lambda: page.get_by_text("t = 0.10 s", exact=False).count() >= 1, timeout=15.0), "seek failed"
        gui_number("θ slice").fill("2")
        gui_number("θ slice").press("Enter")
        assert poll(lambda: page.get_by_text("(slice 2)", exact=False).count() >= 1, timeout=15.0), "θ slider failed"
        assert not page.get_by_text("Follow heading", exact=True).locator(
            "xpath=ancestor::div[.//input[@type='checkbox']][1]").locator("input[type=checkbox]").is_checked()
        page.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def test_live_viewer_in_chromium(browser, tmp_path):
    from layered_safety.viewer import TrialSource, Viewer

    src = TrialSource("one-ball-slow", "multistage", device=TEST_DEVICE)  # what `layered-safety view` serves
    viewer = Viewer(src, port=free_port(), playing=False)
    try:
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(viewer.url)
        page.get_by_role("button", name="Step").wait_for(timeout=30_000)
        assert page.get_by_text("one-ball-slow").count() >= 1  # the scenario dropdown
        t0 = viewer.frame.t
        assert poll(lambda: page.get_by_text(f"t = {t0:.2f} s", exact=False).count() >= 1, timeout=15.0)
        # The scene is not blank: the occupancy, robot, obstacle and cloud cover part of the white page.
        import imageio.v3 as iio

        def drawn():
            img = iio.imread(page.screenshot())[..., :3]
            scene = img[200:, : int(0.7 * img.shape[1])].astype(int)  # below the WebGL notice, left of the GUI
            return float((np.abs(scene - 255).max(axis=-1) > 30).mean())

        assert poll(lambda: drawn() > 0.01), f"only {100 * drawn():.2f} % of the scene is drawn"
        print(f"live scene: {100 * drawn():.2f} % of the pixels drawn")
        # The Step button advances the trial.
        page.get_by_role("button", name="Step").click()
        assert poll(lambda: viewer.frame.t > t0 + 0.05, timeout=30.0), "Step did not advance the source"
        t1 = viewer.frame.t
        assert poll(lambda: page.get_by_text(f"t = {t1:.2f} s", exact=False).count() >= 1, timeout=15.0)
        assert page.get_by_text("MuJoCo trial one-ball-slow", exact=False).count() >= 1
        save("viewer_live.png", page.screenshot(), tmp_path)
        page.close()
    finally:
        viewer.close()
