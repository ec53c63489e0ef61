"""Shared fixtures: the compiled core, free loopback ports, a temporary SQLite path, the shared real logs."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Timing is not behaviour: the suite runs beside other work on a 2-core machine.
settings.register_profile("uavmon", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("uavmon")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


#: Services a test started (``test_service_e2e.start_service``); any still running when the
#: test ends (it failed before stopping them) are killed, never left behind.
STARTED: list = []


@pytest.fixture(autouse=True)
def no_service_left_behind():
    yield
    while STARTED:
        proc = STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port free on 127.0.0.1 right now (for UDP or TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session", autouse=True)
def compiled_core() -> None:
    """Compile the numeric core (``monitor.jit``) once, here, or load its cache: so that no
    service a test starts spends its first seconds in the compiler."""
    from monitor import config
    from monitor.pipeline import warm_up

    warm_up(config.load(None))


@pytest.fixture
def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


@pytest.fixture
def tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


@pytest.fixture
def db_path(tmp_path) -> str:
    return str(tmp_path / "history.db")


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real logs not available: {SHARED_DATA} is absent")
    return SHARED_DATA
