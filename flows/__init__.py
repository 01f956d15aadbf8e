"""Orchestration: Prefect flows, deployments and the ``planetcal`` CLI."""

import os

from planetcal.tasks.settings import PREFECT_DEFAULTS

# Set before Prefect is imported and reads its settings; a user's own value wins. The
# reasons are beside the values (a longer wait for the ephemeral API server to start,
# Prefect's telemetry off).
for _name, _value in PREFECT_DEFAULTS.items():
    os.environ.setdefault(_name, _value)
