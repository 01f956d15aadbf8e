"""Orchestration: Prefect flows, deployments and the ``planetcal`` CLI."""

import os

# Without PREFECT_API_URL Prefect starts an ephemeral API server and waits 20 s for it by
# default. Its first start in a fresh environment (bytecode to compile, a database to
# migrate) took longer on a 2-core box and failed `make demo`; the tests' harness waits
# 180 s. Set here, before Prefect is imported and reads its settings; a user's own value
# wins.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
