"""The console script: every command listed, and bad input is one line with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from monitor.cli import COMMANDS


def uavmon(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "monitor.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_help_lists_every_command():
    out = uavmon("--help").stdout
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", [n for n, e in COMMANDS.items() if isinstance(e, tuple)] +
                         [f"{n} {s}" for n, e in COMMANDS.items() if isinstance(e, dict) for s in e])
def test_every_command_has_help(name):
    r = uavmon(*name.split(), "--help")
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def _one_line_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, r.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_unknown_option():
    _one_line_error(uavmon("run", "--bogus"), "unrecognized arguments: --bogus")


def test_broken_config(tmp_path):
    cfg = tmp_path / "broken.toml"
    cfg.write_text("[service]\nheartbeat_timeout_s = 'soon'\n")
    _one_line_error(uavmon("run", "--config", str(cfg)), str(cfg), "heartbeat_timeout_s")


def test_missing_log(tmp_path):
    _one_line_error(uavmon("replay", str(tmp_path / "nope.tlog"), "--db", str(tmp_path / "x.db")),
                    "nope.tlog")


def test_not_a_log(tmp_path):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"this is not a flight log at all\n" * 50)
    _one_line_error(uavmon("replay", str(junk), "--db", str(tmp_path / "x.db")), "junk.tlog")


def test_bad_mavlink_url():
    _one_line_error(uavmon("run", "--mavlink", "carrier-pigeon://x", "--duration", "1"), "--mavlink")


def test_demo_runs_and_says_where_the_data_went(tmp_path):
    import sqlite3

    db = tmp_path / "demo.db"
    r = uavmon("demo", "--duration", "8", "--db", str(db), "--vehicles", "2")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "History database:" in r.stdout and str(db) in r.stdout
    con = sqlite3.connect(db)
    assert con.execute("SELECT count(DISTINCT vehicle_id) FROM predictions").fetchone()[0] == 2


def test_demo_lists_a_refreshed_alert_once():
    """A standing advisory is re-sent as its time to breach changes: the demo's alert
    lines show each alert once, with its newest message."""
    from monitor.demo import View

    class Sample:
        def __init__(self, vid, payload):
            self.key_expr = f"uavmon/vehicle/{vid}/alert"
            self.payload = type("P", (), {"to_bytes": lambda _self: json.dumps(payload).encode()})()

    view = View()
    for ttb in (9.0, 8.5, 8.0):
        view.on_sample(Sample(2, {"id": "2-zone-1", "level": "advisory", "vehicle_id": 2,
                                  "message": f"in {ttb} s"}))
    view.on_sample(Sample(3, {"id": "3-zone-1", "level": "warning", "vehicle_id": 3, "message": "soon"}))
    lines = [l for l in view.render(1.0).splitlines() if l.startswith("  alert")]
    assert lines == ["  alert advisory vehicle 2: in 8.0 s", "  alert warning  vehicle 3: soon"]


def test_mavlink_port_in_use_is_one_line(tmp_path):
    import socket

    from .conftest import free_port

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        r = uavmon("--log-level", "error", "run", "--mavlink", f"udpin://127.0.0.1:{port}",
                   "--zenoh-listen", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",
                   "--db", str(tmp_path / "h.db"), "--duration", "5")
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and f"cannot listen for MAVLink on udp 127.0.0.1:{port}" in lines[0], r.stderr
