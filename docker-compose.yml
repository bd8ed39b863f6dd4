# The service on one host: the API (+ dashboard), one worker, the 3D viewer.
#   MHIT_TOKEN=$(openssl rand -hex 16) docker compose up --build
# The API binds 0.0.0.0 inside its container, so it refuses to start while MHIT_TOKEN is empty.
# Volumes: `db` holds the SQLite file, `artifacts` the runs the workers upload, `work` the worker's run dirs.
# More workers: `docker compose up --scale worker=3`, or `mhit worker --api URL --token T` on other hosts.

x-common: &common
  build: .
  image: mhit:latest
  restart: unless-stopped

services:
  api:
    <<: *common
    command: ["mhit", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    environment:
      MHIT_TOKEN: ${MHIT_TOKEN:-}
      MHIT_DATA: /data
      MHIT_DB: sqlite:////db/mhit.db
      # The API starts its own viewer on demand on port 8001 (API port + 1) for "Open in 3D viewer".
      MHIT_VIEWER_PORT: "8001"
    ports:
      - "${MHIT_PORT:-8000}:8000"
      - "${MHIT_SERVICE_VIEWER_PORT:-8001}:8001"
    volumes:
      - db:/db
      - artifacts:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 5

  worker:
    <<: *common
    command: ["mhit", "worker", "--api", "http://api:8000", "--work", "/work"]
    environment:
      MHIT_TOKEN: ${MHIT_TOKEN:-}
      MHIT_TORCH_THREADS: ${MHIT_TORCH_THREADS:-2}
    volumes:
      - work:/work
    depends_on:
      api:
        condition: service_healthy
    stop_grace_period: 90s  # SIGTERM: trainers checkpoint, jobs go back to the queue

  viewer:
    <<: *common
    # A standalone viewer that offers every run under the artifacts volume in its Runs dropdown.
    command: ["mhit", "view", "--host", "0.0.0.0", "--port", "8080", "--runs-root", "/data/runs"]
    ports:
      - "${MHIT_VIEWER_PORT:-8080}:8080"
    volumes:
      - artifacts:/data:ro
    depends_on:
      api:
        condition: service_healthy  # the API creates /data/runs

volumes:
  db:
  artifacts:
  work:
