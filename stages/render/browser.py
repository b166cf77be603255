"""The viewer page in a real browser (headless Chromium driven by Playwright): renders of the
page's own WebGL renderer at a capture camera under a light pattern, console errors and the
frame rate. Used to score the page against the captured shots and by the tests."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from pipeline.errors import UsageError

from ..imaging import srgb_to_linear

CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                 "--disable-background-timer-throttling", "--disable-renderer-backgrounding"]
"""Software WebGL (SwiftShader) where there is no GPU, and no throttling of a hidden page."""


def chromium_path() -> str:
    """The Chromium to drive: $PIPELINE_CHROMIUM, else chromium / chromium-browser / google-chrome on PATH."""
    path = os.environ.get("PIPELINE_CHROMIUM") or next(
        (p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p), None)
    if not path:
        raise UsageError("no Chromium found: install it (Debian: apt-get install chromium) or set PIPELINE_CHROMIUM")
    return path


class BrowserPage:
    """The site at `site` served on 127.0.0.1 and open in headless Chromium at `width`×`height`
    (`capture`: the page without its panel, for pixel comparisons)."""

    def __init__(self, site: Path, width: int = 1280, height: int = 720, capture: bool = True, paused: bool = True):
        from playwright.sync_api import sync_playwright

        from pipeline.serve import SiteServer

        if not (Path(site) / "index.html").is_file() or not (Path(site) / "viewer.json").is_file():
            raise UsageError(f"{site}: not a viewer site (no index.html and viewer.json); build one with "
                             f"`pipeline view CAPTURE --static DIR`")
        self.server = SiteServer(Path(site), port=0).start()
        self._pw = sync_playwright().start()
        try:
            self.browser = self._pw.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
            self.page = self.browser.new_page(viewport={"width": int(width), "height": int(height)})
            self.console: list[tuple[str, str]] = []
            self.page.on("console", lambda m: self.console.append((m.type, m.text)))
            self.page.on("pageerror", lambda e: self.console.append(("pageerror", str(e))))
            query = "&".join(q for q, on in (("capture", capture), ("paused", paused)) if on)
            self.page.goto(self.server.url + (f"?{query}" if query else ""))
            self.page.wait_for_function("window.viewer && window.viewer.ready !== undefined")
            self.page.evaluate("window.viewer.ready")
        except Exception:
            self.close()
            raise

    @property
    def errors(self) -> list[str]:
        """Console errors and uncaught exceptions so far."""
        return [text for kind, text in self.console if kind in ("error", "pageerror")]

    def call(self, expression: str, *args):
        return self.page.evaluate(expression, *args)

    def resize(self, width: int, height: int) -> None:
        self.page.set_viewport_size({"width": int(width), "height": int(height)})

    def screenshot(self) -> np.ndarray:
        """The canvas as 8-bit sRGB (H, W, 3), after one frame is rendered."""
        import cv2

        self.call("window.viewer.renderNow()")
        png = self.page.locator("#view").screenshot()
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]

    def render(self, camera: str, weights: dict, width: int, height: int, shadows: bool = True) -> np.ndarray:
        """Linear RGB (H, W, 3) of the page at a capture camera with lights at RGB `weights`
        ({light id: [r, g, b]}, all others off)."""
        self.resize(width, height)
        self.call("([cam, w, s]) => { window.viewer.setShadows(s); window.viewer.setCamera(cam); "
                  "window.viewer.setPattern(w); }", [camera, weights, shadows])
        return srgb_to_linear(self.screenshot().astype(np.float32) / 255.0)

    def frame_rate(self, seconds: float = 3.0) -> float:
        """Frames per second the page renders continuously (its own requestAnimationFrame loop)."""
        before = self.call("window.viewer.resume(), window.viewer.stats().frames")
        self.page.wait_for_timeout(int(seconds * 1000))
        after = self.call("window.viewer.stats().frames")
        self.call("window.viewer.pause()")
        return (after - before) / seconds

    def close(self) -> None:
        for step in (lambda: self.browser.close(), lambda: self._pw.stop(), lambda: self.server.close()):
            try:
                step()
            except Exception:  # noqa: BLE001 - closing what could be opened
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
