"""Every environment variable planetcal reads, in one place (pydantic-settings).

:class:`Settings` declares each variable with its description; code reads a variable
through :func:`env_value` (raw text, as ``os.environ.get`` gives it, so that each reader
keeps its own parsing and error messages) or through :func:`settings`. A fresh
:class:`Settings` is built on every call, so a variable changed at run time (a test's
``monkeypatch.setenv``, ``planetcal serve`` passing cluster options to its children) is
seen at once. Names that a provider plugin declares and that are not listed here are
read from the environment as they are.

``planetcal env`` prints the table of :func:`describe` with secrets redacted.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

PREFECT_DEFAULTS: dict[str, str] = {
    # Without PREFECT_API_URL Prefect starts an ephemeral API server and waits 20 s for it;
    # its first start in a fresh environment (bytecode to compile, a database to migrate)
    # takes longer on a 2-core machine, where `make demo` failed at 20 s.
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "180",
    # Prefect's usage telemetry: on a machine without network every run logged two ERROR
    # lines ("Failed to send telemetry").
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
}
"""Prefect settings the ``planetcal`` command sets before Prefect starts, unless the user
has set them."""


def _var(description: str, name: str) -> Any:
    return Field(default=None, validation_alias=name, description=description)


class Settings(BaseSettings):
    """The environment variables planetcal reads. All are optional; values are the raw
    text of the variable (None when unset)."""

    model_config = SettingsConfigDict(case_sensitive=True, extra="ignore", frozen=True)

    # -- storage ---------------------------------------------------------------------------
    store: str | None = _var(
        "The artifact store shared by every command (site models, calibrations, run "
        "folders): a folder or an fsspec URL such as s3://bucket/planetcal. Default: "
        "PLANETCAL_CACHE/store. The --store option overrides it.",
        "PLANETCAL_STORE",
    )
    cache: str | None = _var(
        "planetcal's cache folder: the default store and the local copies of a remote "
        "store's artifacts. Default: the user cache folder (~/.cache/planetcal, or "
        "$XDG_CACHE_HOME/planetcal).",
        "PLANETCAL_CACHE",
    )
    models: str | None = _var(
        "The ONNX feature models folder (planetcal models build). Default: "
        "~/.cache/planetcal/models.",
        "PLANETCAL_MODELS",
    )
    # -- compute ---------------------------------------------------------------------------
    ort_threads: str | None = _var(
        "onnxruntime intra-op threads per process (an integer >= 1). Default: all cores.",
        "PLANETCAL_ORT_THREADS",
    )
    ort_spin: str | None = _var(
        "1: onnxruntime's idle threads spin instead of sleeping (faster on a dedicated "
        "machine, wasteful on a shared one). Default: 0.",
        "PLANETCAL_ORT_SPIN",
    )
    render_workers: str | None = _var(
        "Processes that render a synthetic world (planetcal synth, demo). Default: the "
        "CPU count, at most 8.",
        "PLANETCAL_RENDER_WORKERS",
    )
    dask_address: str | None = _var(
        "The Dask scheduler the recalibrate flow uses when none is given, e.g. "
        "tcp://10.0.0.5:8786 (planetcal serve sets it for its runs).",
        "PLANETCAL_DASK_ADDRESS",
    )
    dask_cluster: str | None = _var(
        "A cluster spec (infra/dask/<name>.yaml name or a YAML path) for the flow's "
        "default task runner.",
        "PLANETCAL_DASK_CLUSTER",
    )
    dask_workers: str | None = _var(
        "Local Dask worker processes of the flow's default task runner. Default: CPUs / threads.",
        "PLANETCAL_DASK_WORKERS",
    )
    dask_threads: str | None = _var(
        "Threads per local Dask worker of the flow's default task runner. Default: 1.",
        "PLANETCAL_DASK_THREADS",
    )
    worker_image: str | None = _var(
        "The worker container image, substituted into the Kubernetes and dask-gateway "
        "cluster specs (${PLANETCAL_WORKER_IMAGE}).",
        "PLANETCAL_WORKER_IMAGE",
    )
    # -- network ---------------------------------------------------------------------------
    allowed_hosts: str | None = _var(
        "Comma-separated host names: the only hosts camera frames may be fetched from "
        "(a sandboxed run sets 127.0.0.1,localhost). Default: any host.",
        "PLANETCAL_ALLOWED_HOSTS",
    )
    # -- imagery providers -----------------------------------------------------------------
    mapillary_token: SecretStr | None = _var(
        "Mapillary API access token (mapillary provider).", "MAPILLARY_TOKEN"
    )
    mapillary_access_token: SecretStr | None = _var(
        "Mapillary API access token, read when MAPILLARY_TOKEN is unset.",
        "MAPILLARY_ACCESS_TOKEN",
    )
    mapillary_api_url: str | None = _var(
        "Mapillary Graph API base URL. Default: https://graph.mapillary.com.",
        "MAPILLARY_API_URL",
    )
    panoramax_token: SecretStr | None = _var(
        "Bearer token for a Panoramax instance that requires one (optional).",
        "PANORAMAX_TOKEN",
    )
    panoramax_url: str | None = _var(
        "Panoramax STAC API base URL. Default: the meta-catalog https://api.panoramax.xyz.",
        "PANORAMAX_URL",
    )
    bing_maps_key: SecretStr | None = _var(
        "Bing Maps key (bing provider, Streetside cube faces).", "BING_MAPS_KEY"
    )
    bing_maps_rest_url: str | None = _var(
        "Bing Maps REST base URL. Default: https://dev.virtualearth.net.", "BING_MAPS_REST_URL"
    )
    google_maps_api_key: SecretStr | None = _var(
        "Google Maps Platform key (gsv provider; Map Tiles and Street View Static APIs).",
        "GOOGLE_MAPS_API_KEY",
    )
    google_map_tiles_url: str | None = _var(
        "Google Map Tiles API base URL. Default: https://tile.googleapis.com.",
        "GOOGLE_MAP_TILES_URL",
    )
    google_streetview_static_url: str | None = _var(
        "Google Street View Static API base URL. Default: https://maps.googleapis.com.",
        "GOOGLE_STREETVIEW_STATIC_URL",
    )
    gsv_accept_terms: str | None = _var(
        "1: enable the gsv provider, whose terms forbid caching Street View imagery and "
        "using it for image analysis without Google's written permission. Default: off.",
        "PLANETCAL_GSV_ACCEPT_TERMS",
    )


def settings() -> Settings:
    """The environment as it is now."""
    return Settings()


def _fields_by_name() -> dict[str, str]:
    """Environment variable name -> field name."""
    out: dict[str, str] = {}
    for field, info in Settings.model_fields.items():
        alias = info.validation_alias
        if isinstance(alias, str):
            out[alias] = field
    return out


def env_value(name: str) -> str | None:
    """The raw text of the environment variable ``name`` (None when unset), read through
    :class:`Settings` when it declares ``name``, else from the environment (variables a
    provider plugin declares)."""
    field = _fields_by_name().get(name)
    if field is None:
        return os.environ.get(name)
    value = getattr(settings(), field)
    if isinstance(value, SecretStr):
        return value.get_secret_value()
    return value  # type: ignore[no-any-return]


def cache_root() -> Path:
    """planetcal's cache folder: PLANETCAL_CACHE, else the user cache folder
    (platformdirs where installed, else $XDG_CACHE_HOME or ~/.cache) / planetcal."""
    env = env_value("PLANETCAL_CACHE")
    if env:
        return Path(env).expanduser()
    try:
        from platformdirs import user_cache_dir
    except ImportError:
        xdg = os.environ.get("XDG_CACHE_HOME")
        return (Path(xdg) if xdg else Path.home() / ".cache") / "planetcal"
    return Path(user_cache_dir("planetcal", appauthor=False))


def default_store_url() -> str:
    """The store every command shares unless told otherwise: PLANETCAL_STORE, else
    :func:`cache_root` / store."""
    return env_value("PLANETCAL_STORE") or str(cache_root() / "store")


@dataclass(frozen=True)
class VariableInfo:
    """One row of ``planetcal env``: ``value`` is redacted for secrets."""

    name: str
    value: str | None
    secret: bool
    description: str


def describe() -> list[VariableInfo]:
    """Every declared variable with its current value (secrets shown as ``<set>``), then
    the Prefect settings planetcal gives a default to."""
    now = settings()
    rows: list[VariableInfo] = []
    for field, info in Settings.model_fields.items():
        value = getattr(now, field)
        secret = isinstance(value, SecretStr) or "SecretStr" in str(info.annotation)
        shown = None if value is None else ("<set>" if secret else str(value))
        rows.append(VariableInfo(str(info.validation_alias), shown, secret, info.description or ""))
    for name, default in PREFECT_DEFAULTS.items():
        rows.append(
            VariableInfo(
                name,
                os.environ.get(name),
                False,
                f"Read by Prefect; the planetcal command sets {default!r} unless it is set.",
            )
        )
    return rows
