"""Recordings made in the service's viewer appear among the run's artifacts (issue 6, item 7).

Real `mhit serve` with one local worker trains a tiny trot SRB run; the viewer process loads it; headless
Chromium clicks the viser panel's "Save rollout"; the npz + json land in `<run>/recordings/` and
`GET /api/runs/{id}` lists them (kind "rollout"), `GET /api/runs/{id}/artifacts/{name}` serves the same bytes
and the run page's artifact table shows them. A symlink out of the run's folder is never listed, and a
deleted recording leaves the listing.
"""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pytest

from tests.test_dashboard import CHROMIUM, CHROMIUM_ARGS, _start, _stop
from tests.test_viewer_service import TINY, _wait_states

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian chromium is not installed")
playwright_sync = pytest.importorskip("playwright.sync_api")


def _recordings(c, run_id: int) -> dict[str, dict]:
    arts = c.get(f"/api/runs/{run_id}").json()["artifacts"]
    return {a["name"]: a for a in arts if a["name"].startswith("recordings/")}


@pytest.mark.browser
def test_saved_rollout_is_a_downloadable_artifact(tmp_path):
    svc = _start(tmp_path, workers=1)
    try:
        with svc.client() as c, playwright_sync.sync_playwright() as p:
            job = c.post("/api/jobs", json=TINY).json()
            rid = job["run_id"]
            _wait_states(c, [job["id"]])
            assert _recordings(c, rid) == {}
            opened = c.post(f"/api/runs/{rid}/viewer", timeout=200)
            assert opened.status_code == 200, opened.text

            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            page = browser.new_page(viewport={"width": 1360, "height": 900})
            page.set_default_timeout(30_000)
            page.goto(opened.json()["url"])
            page.wait_for_selector("canvas")
            time.sleep(1.0)  # a few recorded steps while the connected browser plays
            page.get_by_role("button", name="Save rollout").click()

            deadline = time.monotonic() + 30
            recs: dict[str, dict] = {}
            while time.monotonic() < deadline:
                recs = _recordings(c, rid)
                if any(n.endswith(".npz") for n in recs) and any(n.endswith(".json") for n in recs):
                    break
                time.sleep(0.3)
            npz = next((n for n in recs if n.endswith(".npz")), None)
            assert npz is not None, recs
            assert {a["kind"] for a in recs.values()} == {"rollout"}, recs
            on_disk = svc.data / "runs" / f"run-{rid:06d}" / npz
            time.sleep(0.5)  # the json is written after the npz: sizes settle
            recs = _recordings(c, rid)
            assert recs[npz]["size"] == on_disk.stat().st_size > 0

            r = c.get(f"/api/runs/{rid}/artifacts/{npz}")
            assert r.status_code == 200 and r.content == on_disk.read_bytes()
            arrays = np.load(io.BytesIO(r.content))
            assert any(k.startswith("lane0/") for k in arrays.files), arrays.files

            page.goto(f"{svc.url}/#/runs/{rid}")
            row = page.locator("#artifacts tr", has_text=npz)
            playwright_sync.expect(row).to_contain_text("rollout")
            assert row.locator("a", has_text="Download").get_attribute("href").endswith(npz)
            browser.close()

            # Only files inside the run's folder: a symlink to a file elsewhere is neither listed nor served.
            outside = tmp_path / "secret.json"
            outside.write_text("{}")
            (on_disk.parent / "leak.json").symlink_to(outside)
            assert "recordings/leak.json" not in _recordings(c, rid)
            assert c.get(f"/api/runs/{rid}/artifacts/recordings/leak.json").status_code in (400, 404)
            # A recording deleted from the folder leaves the listing.
            on_disk.unlink()
            assert npz not in _recordings(c, rid)
    finally:
        _stop(svc.proc)
