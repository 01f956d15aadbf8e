"""Shared test fixtures. ``SHARED_DATA`` is ../shared/data beside the checkout."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


_real_connect = socket.socket.connect


def _guarded_connect(self: socket.socket, address: object) -> object:
    # No test may reach the network: only loopback and unix sockets are allowed.
    if isinstance(address, tuple) and address:
        host = str(address[0])
        if not (host.startswith("127.") or host in ("::1", "localhost", "0.0.0.0")):
            raise OSError(f"tests may not reach the network (tried {address!r})")
    return _real_connect(self, address)  # type: ignore[arg-type]


@pytest.fixture(autouse=True)
def _no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(socket.socket, "connect", _guarded_connect)


@pytest.fixture(autouse=True, scope="session")
def _no_user_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    # No test writes to the user's cache folder: planetcal's cache and the store every
    # command shares default to a folder of the session (worker processes inherit it).
    root = tmp_path_factory.mktemp("planetcal-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PLANETCAL_CACHE", str(root))
        mp.setenv("PLANETCAL_STORE", str(root / "store"))
        yield


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"shared data not found at {SHARED_DATA}; the checkout needs ../shared/data")
    return SHARED_DATA
