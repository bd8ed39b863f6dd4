"""`/docs` in headless Chromium with every request outside the API blocked: Swagger UI renders the schema."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_service_support import CHROMIUM, CHROMIUM_ARGS, ApiProcess

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian chromium is not installed"),
]
playwright_sync = pytest.importorskip("playwright.sync_api")


def test_docs_render_offline(tmp_path):
    from server.routers.docs import swagger_ui_dir

    if swagger_ui_dir() is None:
        pytest.skip("swagger-ui-bundle-v2 is not installed (pip install -e .)")
    api = ApiProcess(tmp_path / "data", viewer="off").start()
    try:
        with playwright_sync.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page()
            outside: list[str] = []

            def route(r) -> None:
                if r.request.url.startswith(api.url):
                    r.continue_()
                else:  # no internet: anything else would fail on an offline machine
                    outside.append(r.request.url)
                    r.abort()

            page.route("**/*", route)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{api.url}/docs")
            page.wait_for_selector(".opblock", timeout=30000)
            paths = page.locator(".opblock-summary-path").all_inner_texts()
            assert any("/api/jobs" in t for t in paths) and any(
                "/api/runs/{run_id}/metrics" in t for t in paths
            )
            assert "OAS 3.1" in page.locator(".info").inner_text()
            browser.close()
        assert outside == [] and errors == []
    finally:
        api.stop()
