"""schemathesis over the OpenAPI schema: no generated request makes the API answer 5xx (SSE left out).

The app runs against a real SQLite file with a few records, so that ids in generated paths hit real rows.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from server.app import create_app
from server.settings import Settings

_DATA = Path(tempfile.mkdtemp(prefix="mhit-schema-"))
app = create_app(Settings(data=_DATA))
schema = schemathesis.openapi.from_asgi("/openapi.json", app).exclude(path="/api/events")


@pytest.fixture(scope="module", autouse=True)
def _lifespan():
    with TestClient(app) as c:  # runs the lifespan: migrations, the service state, the reaper
        job = c.post(
            "/api/jobs", json={"motion": "trot", "method": "srb", "iterations": 5, "num_envs": 2}
        ).json()
        c.post("/api/jobs", json={"motion": "trot", "method": "dt", "from_run_id": job["run_id"]})
        c.post(
            "/api/experiments",
            json={"name": "e", "motion": "trot", "methods": ["mhit", "vanilla"], "seeds": 1},
        )
        spec = c.post("/api/worker/claim", json={"worker_id": "w"}).json()
        c.post(
            f"/api/worker/jobs/{spec['job_id']}/metrics",
            json={
                "lease_token": spec["lease_token"],
                "items": [{"iteration": 0, "metrics": {"return": 1.0}}],
            },
        )
        yield
    shutil.rmtree(_DATA, ignore_errors=True)


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case):
    case.call_and_validate(checks=[not_a_server_error])
