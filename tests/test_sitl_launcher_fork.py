"""gcs.sitl.launcher.start_child: a child forked from the launcher runs `mqs ARGS` as a fresh
interpreter would (its exit status, its environment, its signals), and the launcher falls back
to a fresh interpreter when another thread runs (fork copies only the calling thread)."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import pytest

from gcs.sitl.launcher import ForkedChild, free_udp_ports, start_child
from mavwire.endpoint import UdpEndpoint
from mavwire.link import Link
from mavwire.signing import DEFAULT_ENV_VAR as KEY_ENV
from mavwire.signing import SigningKey

pytestmark = pytest.mark.timeout(120)


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, **extra}


def test_a_forked_child_exits_with_the_commands_status(tmp_path, capfd):
    """A forked child runs the process commands (`mqs vehicle`, `mqs gcs`) as `mqs` would:
    one line and status 2 for bad input, 0 for --help; the rest of the CLI is not theirs."""
    bad = tmp_path / "bad.toml"
    bad.write_text("not [ a scenario\n")
    child = start_child(["vehicle", "--sysid", "1", "--scenario", str(bad)], _env())
    assert isinstance(child, ForkedChild)
    assert child.wait(timeout=60) == 2  # bad input, as `mqs vehicle` says
    err = capfd.readouterr().err
    assert "bad.toml" in err and "Traceback" not in err
    good = start_child(["vehicle", "--help"], _env())
    assert good.wait(timeout=60) == 0
    assert "--sysid" in capfd.readouterr().out
    other = start_child(["scenario", "show"], _env())
    assert other.wait(timeout=60) == 2
    assert "invalid choice: 'scenario'" in capfd.readouterr().err


def test_a_forked_child_has_the_given_environment(tmp_path):
    """The run's key reaches a vehicle only through the environment it is given."""
    key = SigningKey.generate()
    with UdpEndpoint() as gcs:
        ports = free_udp_ports(8)
        args = ["vehicle", "--sysid", "2", "--gcs", f"127.0.0.1:{gcs.address[1]}"]
        args += ["--truth-ports", ",".join(map(str, ports))]
        keyless = {k: v for k, v in os.environ.items() if k != KEY_ENV}
        assert start_child(args, keyless).wait(timeout=60) == 2  # no key: refused
        child = start_child(args, {**keyless, KEY_ENV: key.to_hex()})
        try:
            rx = Link(gcs, 250, 190, key)
            deadline = time.monotonic() + 60
            got = []
            while not got and time.monotonic() < deadline:
                rx.wait(0.5)
                got = [f for f in rx.receive() if f.msg.get_type() == "HEARTBEAT"]
            assert got and got[0].sysid == 2 and got[0].msg._signed  # signed with that key
        finally:
            child.send_signal(signal.SIGTERM)
            child.wait(timeout=30)
    assert KEY_ENV not in os.environ or os.environ[KEY_ENV] != key.to_hex()


def test_a_forked_vehicle_stops_on_sigterm_and_dies_on_sigkill():
    ports = free_udp_ports(9)
    args = ["vehicle", "--sysid", "1", "--no-signing", "--gcs", f"127.0.0.1:{ports[0]}"]
    args += ["--truth-ports", ",".join(map(str, ports[1:]))]
    calm = start_child(args, _env())
    time.sleep(1.0)
    assert calm.poll() is None  # flying (announcing itself) until told
    calm.send_signal(signal.SIGTERM)
    assert calm.wait(timeout=30) == 0  # a vehicle told to stop exits 0
    stuck = start_child(args, _env())
    time.sleep(0.5)
    stuck.kill()
    assert stuck.wait(timeout=30) == -signal.SIGKILL


def test_with_another_thread_running_the_child_is_a_fresh_interpreter():
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        child = start_child(["scenario", "show"], _env(), nice=True)
        assert isinstance(child, subprocess.Popen)
        assert child.wait(timeout=60) == 0
    finally:
        stop.set()
        t.join()
    # and whenever asked (a command whose exit handlers must run: the fusion center)
    fresh = start_child(["scenario", "show"], _env(), fork=False)
    try:
        assert isinstance(fresh, subprocess.Popen)
    finally:
        assert fresh.wait(timeout=60) == 0
