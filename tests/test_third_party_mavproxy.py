"""MAVProxy (headless: --daemon --non-interactive) flies a standalone `mqs vehicle`.

MAVProxy takes no stdin in daemon mode, so the test hands it commands through a tiny MAVProxy
module (written to a temp dir, loaded with --load-module): each line the test appends to a file
goes to MAVProxy's own command parser (`mode`, `arm throttle`, `takeoff`, `position`), exactly
as typed at its prompt. The test watches the vehicle through MAVProxy's --out forward with
pymavlink's common.xml bindings. Every process is ended, always.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common
from requires import mavproxy_executable

from gcs.sitl.launcher import free_udp_ports

MAVPROXY = mavproxy_executable()
pytestmark = pytest.mark.requires("mavproxy")

SYSID = 4
SPEEDUP = 5.0
CUSTOM_GUIDED = 4  # MQS_CUSTOM_MODE (ArduCopter's GUIDED number)

DRIVER = '''
"""Feed MAVProxy commands from a file, one per line, as if typed at its prompt."""
import os
from MAVProxy.modules.lib import mp_module


class Inbox(mp_module.MPModule):
    def __init__(self, mpstate):
        super().__init__(mpstate, "mqs_inbox")
        self.path = os.environ["MQS_MAVPROXY_INBOX"]
        self.done = 0

    def idle_task(self):
        with open(self.path) as fh:
            lines = fh.read().splitlines()
        for line in lines[self.done:]:
            self.mpstate.functions.process_stdin(line)
        self.done = len(lines)


def init(mpstate):
    return Inbox(mpstate)
'''


class Watcher:
    """Receives what MAVProxy forwards (--out) and parses it with common.xml only."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.mav = common.MAVLink(None, 254, 1)
        self.mav.robust_parsing = True

    def until(self, pred, seconds: float, what: str):
        end = time.monotonic() + seconds
        seen: set[str] = set()
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                seen.add(m.get_type())
                if m.get_srcSystem() == SYSID and pred(m):
                    return m
        raise AssertionError(f"no {what} within {seconds} s; saw {sorted(seen)}")


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    return out


@pytest.fixture
def flight(tmp_path):
    master, out, vehicle_port = free_udp_ports(3)
    (tmp_path / "mqs_inbox.py").write_text(DRIVER)
    inbox = tmp_path / "inbox.txt"
    inbox.write_text("")
    env = dict(os.environ, PYTHONPATH=str(tmp_path), MQS_MAVPROXY_INBOX=str(inbox))
    env["HOME"] = str(tmp_path)  # MAVProxy reads ~/.mavinit.scr and writes state there
    mavproxy = [sys.executable, str(MAVPROXY)]
    mavproxy += [f"--master=udpin:127.0.0.1:{master}", f"--out=udp:127.0.0.1:{out}"]
    mavproxy += ["--daemon", "--non-interactive", "--no-state", "--load-module=mqs_inbox"]
    vehicle = [sys.executable, "-m", "gcs", "vehicle", "--sysid", str(SYSID), "--standalone"]
    vehicle += ["--port", str(vehicle_port), "--gcs", f"127.0.0.1:{master}", "--no-signing"]
    vehicle += ["--speedup", str(SPEEDUP)]
    watcher = Watcher(out)
    procs: list[subprocess.Popen] = []
    try:
        procs.append(
            subprocess.Popen(
                mavproxy, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
            )
        )
        procs.append(subprocess.Popen(vehicle, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))

        def say(line: str) -> None:
            with open(inbox, "a") as fh:
                fh.write(line + "\n")

        yield say, watcher, procs
    finally:
        watcher.sock.close()
        logs = [_stop(p) for p in procs]
        (tmp_path / "mavproxy.log").write_text(logs[0] if logs else "")


def test_mavproxy_switches_to_guided_arms_takes_off_and_flies_to_a_position(flight) -> None:
    say, w, procs = flight
    w.until(lambda m: m.get_type() == "HEARTBEAT", 40.0, "the vehicle's HEARTBEAT via MAVProxy")
    time.sleep(1.0)  # let MAVProxy pick its target from the heartbeat
    hb = w.until(lambda m: m.get_type() == "HEARTBEAT", 5.0, "a HEARTBEAT")
    # MAVProxy names a quadrotor's custom modes with ArduCopter's table (pymavlink's
    # mode_mapping_bynumber), whatever its autopilot: the mqs modes use those numbers
    assert mavutil.mode_string_v10(hb) == "LOITER"  # HOLD, landed and disarmed
    say("mode guided")
    ack = w.until(
        lambda m: m.get_type() == "COMMAND_ACK" and m.command == common.MAV_CMD_DO_SET_MODE,
        10.0,
        "DO_SET_MODE ack",
    )
    assert ack.result == common.MAV_RESULT_ACCEPTED
    hb = w.until(
        lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == CUSTOM_GUIDED, 5.0, "GUIDED"
    )
    assert mavutil.mode_string_v10(hb) == "GUIDED"
    say("arm throttle")
    ack = w.until(
        lambda m: (
            m.get_type() == "COMMAND_ACK" and m.command == common.MAV_CMD_COMPONENT_ARM_DISARM
        ),
        10.0,
        "ARM ack",
    )
    assert ack.result == common.MAV_RESULT_ACCEPTED
    say("takeoff 2.5")
    ack = w.until(
        lambda m: m.get_type() == "COMMAND_ACK" and m.command == common.MAV_CMD_NAV_TAKEOFF,
        10.0,
        "TAKEOFF ack",
    )
    assert ack.result == common.MAV_RESULT_ACCEPTED
    w.until(
        lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.z + 2.5) < 0.05,
        20.0,
        "LOCAL_POSITION_NED at 2.5 m",
    )
    # MAVProxy's `position` sends SET_POSITION_TARGET_LOCAL_NED in BODY_NED, position only:
    # absolute NED per common.xml
    say("position 2 -1 -3")
    w.until(
        lambda m: (
            m.get_type() == "LOCAL_POSITION_NED"
            and abs(m.x - 2) < 0.03
            and abs(m.y + 1) < 0.03
            and abs(m.z + 3) < 0.03
        ),
        25.0,
        "LOCAL_POSITION_NED at the commanded position",
    )
    assert all(p.poll() is None for p in procs)
