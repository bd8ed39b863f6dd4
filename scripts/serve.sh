#!/usr/bin/env bash
# Starts the whole service on its embedded defaults: API + dashboard + local workers + viewer, SQLite under ./data.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/bootstrap.sh"
exec "$root/.venv/bin/mhit" serve "$@"
