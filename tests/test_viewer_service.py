"""The service's 3D viewer end to end: real `mhit serve`, SQLite file, worker, `mhit train`, viser and Chromium.

Two tiny trot SRB runs are trained by a real worker process. `POST /api/runs/{id}/viewer` starts the viewer
process on demand and answers the viser page's address; the viewer's own state (its lanes, their run folders
and scene nodes) shows the run; later calls reuse the process; two runs open side by side; a run without a
checkpoint gets a clear 409; a killed viewer is restarted by the next request and `mhit serve` stops it on
shutdown; in headless Chromium the run page's button opens the viewer in a new tab.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from tests.test_dashboard import CHROMIUM, CHROMIUM_ARGS, FAST, REPO, Service, _start, _stop

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian chromium is not installed")
playwright_sync = pytest.importorskip("playwright.sync_api")

TINY = {"motion": "trot", "method": "srb", "iterations": 2, "num_envs": 8, "overrides": FAST}


def _wait_states(c: httpx.Client, job_ids: list[int], timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        states = [c.get(f"/api/jobs/{j}").json()["state"] for j in job_ids]
        if all(s == "succeeded" for s in states):
            return
        assert not any(s in ("failed", "cancelled") for s in states), states
        time.sleep(0.5)
    raise AssertionError(f"jobs {job_ids} did not succeed in {timeout} s: {states}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) counts as gone.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _worker(svc: Service) -> subprocess.Popen:
    env = {**os.environ, "MHIT_TORCH_THREADS": "1"}
    cmd = [sys.executable, "-m", "jobs.cli", "worker", "--api", svc.url, "--slots", "2", "--threads", "1"]
    cmd += ["--work", str(svc.data / "work")]
    log = open(svc.data / "worker.log", "wb")  # noqa: SIM115 - closed with the process
    return subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )


@pytest.mark.browser
def test_run_opens_in_one_reused_viewer_process(tmp_path):
    # No local worker: the runs stay queued (no checkpoint) until this test starts one.
    svc = _start(tmp_path, workers=0)
    worker = None
    new_pid = None
    try:
        with svc.client() as c, playwright_sync.sync_playwright() as p:
            # A one-method sweep over two seeds: runs A (seed 0) and B (seed 1), and an experiment page.
            sweep = {"name": "viewer", "motion": "trot", "methods": ["srb"], "seeds": 2, "iterations": 2}
            sweep |= {"srb_iterations": 2, "num_envs": 8, "overrides": FAST}
            exp = c.post("/api/experiments", json=sweep).json()
            jobs = c.get("/api/jobs", params={"experiment_id": exp["id"]}).json()["items"]
            a, b = sorted(jobs, key=lambda j: j["seed"])
            assert a["viewer_url"] == f"/api/runs/{a['run_id']}/viewer"
            assert c.get(f"/api/runs/{a['run_id']}").json()["viewer_url"] == a["viewer_url"]

            # No checkpoint yet: a clear 409, and no viewer process was started for it.
            r = c.post(a["viewer_url"])
            assert r.status_code == 409 and "no checkpoint yet" in r.json()["detail"], r.text
            assert c.get("/api/viewer").json()["running"] is False
            r = c.post("/api/viewer", json={"run_ids": [a["run_id"], 10**6]})
            assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "run_ids"], r.text

            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
            page = browser.new_page(viewport={"width": 1360, "height": 900})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.set_default_timeout(20_000)
            page.goto(f"{svc.url}/#/jobs/{a['id']}")
            page.click("#viewer-open")
            playwright_sync.expect(page.locator("#viewer-error")).to_contain_text("no checkpoint yet")

            worker = _worker(svc)
            _wait_states(c, [a["id"], b["id"]])

            # First open: the viewer process starts and shows run A (SRB + full-body lanes of its folder).
            # The load runs beside the event loop: while it is in flight the API answers and says so.
            with ThreadPoolExecutor(1) as pool:
                opening = pool.submit(c.post, a["viewer_url"], timeout=200)
                seen_busy = False
                while not opening.done():
                    state = c.get("/api/viewer", timeout=10).json()
                    seen_busy |= state["busy"] and not opening.done()
                    time.sleep(0.1)
                r = opening.result()
            assert seen_busy, "GET /api/viewer never answered while the first load was in flight"
            assert r.status_code == 200, r.text
            first = r.json()
            url, pid = first["url"], first["pid"]
            assert url == f"http://127.0.0.1:{first['port']}" and first["run_ids"] == [a["run_id"]]
            html = httpx.get(url, timeout=10).text
            assert "<html" in html.lower() and "viser" in html.lower()
            state = c.get("/api/viewer").json()
            run_a = str(svc.data.resolve() / "runs" / f"run-{a['run_id']:06d}")
            assert state["running"] and state["pid"] == pid and state["url"] == url
            assert [lane["kind"] for lane in state["lanes"]] == ["srb", "fullbody"]
            assert all(lane["meta"]["run"] == run_a for lane in state["lanes"])
            assert all(lane["nodes"] >= 5 for lane in state["lanes"]), state["lanes"]  # drawn in the scene
            assert _alive(pid)

            # Reused: the same process and address; then two runs side by side in it.
            again = c.post(a["viewer_url"], timeout=200).json()
            assert (again["pid"], again["url"]) == (pid, url)
            both = c.post("/api/viewer", json={"run_ids": [a["run_id"], b["run_id"]]}, timeout=200).json()
            assert (both["pid"], both["url"], both["run_ids"]) == (pid, url, [a["run_id"], b["run_id"]])
            runs = [lane["meta"]["run"] for lane in both["lanes"]]
            assert [lane["kind"] for lane in both["lanes"]] == ["srb", "fullbody", "fullbody"]
            assert runs[1] == run_a and runs[2].endswith(f"run-{b['run_id']:06d}")
            assert c.get("/api/viewer").json()["starts"] == 1

            # The experiment page opens the chosen seed's runs of the ticked methods.
            page.goto(f"{svc.url}/#/experiments/{exp['id']}")
            page.select_option("#viewer-seed", "1")
            with page.expect_popup(timeout=60_000) as popup_info:
                page.click("#viewer-compare")
            popup_info.value.wait_for_url(f"{url}/**", timeout=60_000)
            popup_info.value.close()
            state = c.get("/api/viewer").json()
            assert state["run_ids"] == [b["run_id"]] and state["pid"] == pid
            assert state["lanes"][1]["meta"]["run"].endswith(f"run-{b['run_id']:06d}")

            # The run page's button loads the run and opens the viewer's page in a new tab.
            page.goto(f"{svc.url}/#/runs/{a['run_id']}")
            with page.expect_popup(timeout=60_000) as popup_info:
                page.click("#viewer-open")
            tab = popup_info.value
            tab.wait_for_url(f"{url}/**", timeout=60_000)
            tab.wait_for_selector("canvas", timeout=30_000)
            # The connected browser plays the rollout (nobody watching: paused, to spare the trainers' cores).
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                state = c.get("/api/viewer").json()
                if state["clients"] >= 1 and state["playing"]:
                    break
                time.sleep(0.3)
            assert state["clients"] >= 1 and state["playing"], state
            assert [lane["kind"] for lane in state["lanes"]] == ["srb", "fullbody"]  # back to run A alone
            browser.close()
            assert not errors, errors

            # A dead viewer is replaced by the next request.
            os.kill(pid, signal.SIGKILL)
            time.sleep(0.3)
            r = c.post(a["viewer_url"], timeout=200)
            assert r.status_code == 200, r.text
            new_pid = r.json()["pid"]
            assert new_pid != pid and _alive(new_pid)
            assert c.get("/api/viewer").json()["starts"] == 2

            # A checkpoint the viewer cannot load is a 409 with its reason; the viewer stays up.
            ckpt = svc.data / "runs" / f"run-{b['run_id']:06d}" / "checkpoints" / "latest.pt"
            ckpt.write_bytes(b"not a checkpoint")
            r = c.post(b["viewer_url"], timeout=200)
            assert r.status_code == 409 and "cannot load its policy" in r.json()["detail"], r.text
            assert c.get("/api/viewer").json()["pid"] == new_pid
    finally:
        if worker is not None:
            os.killpg(worker.pid, signal.SIGTERM)
            worker.wait(timeout=30)
        _stop(svc.proc)
    # `mhit serve` stopped its viewer process with it (the viewer has a session of its own: only the API
    # could have stopped it).
    assert new_pid is not None
    deadline = time.monotonic() + 10
    while _alive(new_pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _alive(new_pid)


def test_viewer_off_is_a_clear_503(tmp_path):
    svc = _start(tmp_path, workers=0, env={"MHIT_VIEWER": "off"})
    try:
        with svc.client() as c:
            job = c.post("/api/jobs", json=TINY).json()
            assert job["viewer_url"] is None
            r = c.post(f"/api/runs/{job['run_id']}/viewer")
            assert r.status_code == 503 and "MHIT_VIEWER=off" in r.json()["detail"], r.text
            assert c.get("/api/viewer").json()["mode"] == "off"
    finally:
        _stop(svc.proc)
