"""The web viewer in a real browser for the tests: Debian's chromium driven by
Playwright (PyPI), the exported folder served over loopback.  No browser is
downloaded: Playwright runs the system's /usr/bin/chromium (CHROMIUM overrides).
Where either is missing the tests skip, or fail under CI=true (.ci/setup installs
both)."""
import functools
import http.server
import os
import socketserver
import threading

import numpy as np
import pytest

CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"]


def _missing(what):
    message = f"{what} is missing: bash .ci/setup installs it"
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


def require():
    """The playwright.sync_api module, or skip (fail under CI=true)."""
    try:
        from playwright import sync_api
    except ImportError:
        _missing("Playwright (pip install playwright)")
    if not os.access(CHROMIUM, os.X_OK):
        _missing(f"Chromium ({CHROMIUM}; apt-get install chromium)")
    return sync_api


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


class Chromium:
    """One headless Chromium (one Playwright per thread: tests share it)."""

    def __init__(self, extra_args=()):
        sync_api = require()
        self.playwright = sync_api.sync_playwright().start()
        self.browser = self.playwright.chromium.launch(executable_path=CHROMIUM, args=ARGS + list(extra_args))

    def close(self):
        self.browser.close()
        self.playwright.stop()


class Site:
    """Pages of ``folder``, served on loopback, shown by a ``Chromium``; any request
    elsewhere is refused and listed in ``outside`` (the viewer needs no network)."""

    def __init__(self, chromium, folder):
        self.browser = chromium.browser
        self.server = socketserver.TCPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(folder)))
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        self.base = f"http://127.0.0.1:{self.server.server_address[1]}/"
        self.errors = []
        self.outside = []           # requests to anywhere but this server: there must be none

    def _route(self, route):
        if route.request.url.startswith(self.base):
            route.continue_()
        else:
            self.outside.append(route.request.url)
            route.abort()

    def open(self, query="", size=(320, 200), timeout=60000):
        """A page of index.html?query at ``size`` (CSS px), once it set data-ready (or an error)."""
        page = self.browser.new_page(viewport={"width": int(size[0]), "height": int(size[1])})
        page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        page.route("**/*", self._route)
        page.goto(self.base + "index.html" + (f"?{query}" if query else ""))
        page.wait_for_function("document.body.dataset.ready === '1' || !!document.body.dataset.error",
                               timeout=timeout)
        error = page.evaluate("document.body.dataset.error || ''")
        if error:
            raise AssertionError(f"the viewer failed: {error}")
        return page

    def linear_shot(self, query, size):
        """The page's pixels (H, W, 3) as linear RGB (the viewer writes sRGB)."""
        from io import BytesIO
        from PIL import Image
        page = self.open(query, size)
        png = page.screenshot()
        page.close()
        rgb = np.asarray(Image.open(BytesIO(png)).convert("RGB"), dtype=np.float64) / 255.0
        return srgb_to_linear(rgb)

    def close(self):
        self.server.shutdown()
        self.server.server_close()
