"""Headless Chromium on a viewer: the flags that work on machines without a GPU, and a screenshot helper.

Debian's Chromium driven by Playwright; WebGL runs on SwiftShader (viser then shows a "software rendering"
toast). Used by the tests, `mhit bench viewer --browser` and for screenshots in the docs.
"""

from __future__ import annotations

import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
# the flags every headless launch here uses (no sandbox, no GPU, no background traffic)
CHROMIUM_BASE_ARGS: list[str] = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
# the viewer's: WebGL on SwiftShader as well
CHROMIUM_ARGS: list[str] = [*CHROMIUM_BASE_ARGS, "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def screenshot(url: str, path: str | Path, wait_s: float = 4.0, width: int = 1280, height: int = 800) -> Path:
    """Open `url` in headless Chromium, let the scene arrive and render, and save a PNG of the page."""
    from playwright.sync_api import sync_playwright

    path = Path(path)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url, wait_until="load")
            page.locator("canvas").first.wait_for(state="visible", timeout=30000)
            time.sleep(wait_s)
            page.screenshot(path=str(path))
        finally:
            browser.close()
    return path
