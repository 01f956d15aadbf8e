"""Find imagery providers through the ``planetcal.providers`` entry-point group.

A provider is any class with a ``name`` and the two methods of
:class:`~planetcal.tasks.imagery.providers.base.ImageryProvider`; a package makes it available by naming it
in its ``pyproject.toml`` (see ``docs/providers.md``)::

    [project.entry-points."planetcal.providers"]
    myservice = "my_package.provider:MyProvider"

Optional class attributes the registry reads: ``credential_env`` (names of environment
variables holding credentials; the first set one is used), ``opt_in`` (True when the
provider refuses to run until the user enables it) and ``opt_in_env`` (the variable that
enables it).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from planetcal.tasks.imagery.providers.base import ImageryProvider, ProviderError
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

GROUP = "planetcal.providers"


@dataclass(frozen=True)
class ProviderInfo:
    """One registered provider as ``planetcal providers list`` shows it."""

    name: str
    target: str  # "module:Class" from the entry point
    credential_env: tuple[str, ...]
    credentials_configured: bool | None  # None: the provider needs none
    opt_in: bool
    opt_in_env: str | None
    enabled: bool  # False for an opt-in provider not yet enabled
    distribution: str | None
    load_error: str | None = None
    credentials_required: bool = True


def _entry_points() -> dict[str, EntryPoint]:
    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=GROUP):
        if ep.name in found and found[ep.name].value != ep.value:
            log.warning(
                "two providers are registered as %r (%s and %s); using %s",
                ep.name,
                found[ep.name].value,
                ep.value,
                found[ep.name].value,
            )
            continue
        found.setdefault(ep.name, ep)
    return found


def provider_names() -> list[str]:
    """Names of all registered providers, sorted."""
    return sorted(_entry_points())


def provider_class(name: str) -> type:
    """The class registered as ``name``; :class:`ProviderError` naming the known ones."""
    eps = _entry_points()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none"
        raise ProviderError(
            f"unknown imagery provider {name!r} (registered: {known}); install the package "
            f"that provides it, or register it under the entry-point group {GROUP!r}"
        )
    try:
        cls = eps[name].load()
    except Exception as exc:
        raise ProviderError(
            f"provider {name!r} is registered as {eps[name].value} but cannot be imported: {exc}"
        ) from exc
    if not isinstance(cls, type):
        raise ProviderError(f"provider {name!r} ({eps[name].value}) is not a class")
    return cls


def get_provider(name: str, **options: Any) -> ImageryProvider:
    """Instantiate the provider registered as ``name`` with keyword ``options``.

    Folder providers (``local``, ``synthetic``) need ``root``; HTTP providers take
    ``cache_dir``, ``offline``, ``base_url`` and ``http`` (see their classes).
    """
    cls = provider_class(name)
    try:
        provider = cls(**options)
    except TypeError as exc:
        raise ProviderError(
            f"provider {name!r} rejected its options {sorted(options)}: {exc}"
        ) from exc
    if not isinstance(provider, ImageryProvider):
        raise ProviderError(
            f"provider {name!r} ({cls.__module__}.{cls.__qualname__}) lacks search/fetch/name"
        )
    return provider


def open_provider(name: str, **options: Any) -> ImageryProvider:
    """Like :func:`get_provider` but passes only the options the class's ``__init__`` accepts.

    For callers that hold a generic set of options for every camera (``root`` for folder
    providers, ``cache_dir``/``offline`` for HTTP ones) and do not know which provider
    takes which. Options that are None are dropped too.
    """
    cls = provider_class(name)
    accepted = _accepted_options(cls)
    chosen = {
        k: v for k, v in options.items() if v is not None and (accepted is None or k in accepted)
    }
    return get_provider(name, **chosen)


def _accepted_options(cls: type) -> set[str] | None:
    """Keyword names ``cls(...)`` accepts, following ``**kwargs`` up the base classes'
    ``__init__``; None when an ``__init__`` passes ``**kwargs`` to nothing we can see."""
    names: set[str] = set()
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        if klass is object:
            return names
        params = inspect.signature(init).parameters
        names |= {
            n
            for n, p in params.items()
            if n != "self" and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
        }
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            return names
    return None


def _info(name: str, ep: EntryPoint) -> ProviderInfo:
    dist = getattr(getattr(ep, "dist", None), "name", None)
    try:
        cls = ep.load()
    except Exception as exc:
        return ProviderInfo(name, ep.value, (), None, False, None, False, dist, str(exc))
    from planetcal.tasks.settings import env_value

    cred_env = tuple(getattr(cls, "credential_env", ()) or ())
    configured = any(env_value(v) for v in cred_env) if cred_env else None
    opt_in = bool(getattr(cls, "opt_in", False))
    opt_in_env = getattr(cls, "opt_in_env", None)
    enabled = (not opt_in) or bool(opt_in_env and env_value(opt_in_env) == "1")
    required = bool(getattr(cls, "credentials_required", bool(cred_env)))
    return ProviderInfo(
        name, ep.value, cred_env, configured, opt_in, opt_in_env, enabled, dist, None, required
    )


def list_providers() -> list[ProviderInfo]:
    """Every registered provider, sorted by name; a plugin that fails to import is listed
    with its ``load_error`` instead of breaking the list."""
    return [_info(n, ep) for n, ep in sorted(_entry_points().items())]
