"""A plain pymavlink station (common.xml only) flies a standalone `mqs vehicle` over loopback.

The vehicle runs as its own process (`python -m gcs vehicle --standalone`), real-time clock at
a speed-up, and the station is a UDP socket with pymavlink's shipped common.xml bindings: it
sees the heartbeat and mode, switches to GUIDED, arms, takes off, sends a position target and
watches LOCAL_POSITION_NED converge to it. Signed runs accept only signed commands.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from gcs.sitl.launcher import free_udp_ports
from mavwire.frames import GeodeticOrigin, geodetic_from_enu
from mavwire.link import signing_timestamp
from mavwire.signing import SigningKey

SYSID = 3
SPEEDUP = 5.0
CUSTOM_HOLD, CUSTOM_GUIDED = 5, 4  # MQS_CUSTOM_MODE: ArduCopter's LOITER and GUIDED numbers
CUSTOM_LAND = 9  # and its LAND
DEFAULT_ORIGIN = GeodeticOrigin(47.397742, 8.545594, 488.0)  # `mqs vehicle`'s --origin default


class Station:
    """A minimal common.xml ground station on one UDP socket (sysid 255)."""

    def __init__(self, port: int, key: SigningKey | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.mav = common.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key.secret
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp(time.time())
        self.vehicle: tuple[str, int] | None = None
        self.last: dict[str, object] = {}

    def poll(self, seconds: float) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_srcSystem() == SYSID:
                    self.vehicle = addr
                    self.last[m.get_type()] = m
                    out.append(m)
        return out

    def until(self, pred, seconds: float, what: str):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for m in self.poll(0.05):
                if pred(m):
                    return m
        raise AssertionError(f"no {what} within {seconds} s; last: {sorted(self.last)}")

    def send(self, msg) -> None:
        assert self.vehicle is not None
        self.sock.sendto(msg.pack(self.mav), self.vehicle)

    def command(self, command: int, *params: float, expect: int | None = None) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        self.send(common.MAVLink_command_long_message(SYSID, 1, command, 0, *p))
        return self._ack(command, expect)

    def command_int(
        self, command: int, frame: int, params: tuple, xyz: tuple, expect: int | None = None
    ) -> int:
        """COMMAND_INT: params 1..4, then x, y (int32) and z."""
        self.send(common.MAVLink_command_int_message(SYSID, 1, frame, command, 0, 0, *params, *xyz))
        return self._ack(command, expect)

    def _ack(self, command: int, expect: int | None) -> int:
        ack = self.until(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, 5.0, "COMMAND_ACK"
        )
        if expect is not None:
            assert ack.result == expect, (command, ack.result)
        return ack.result

    def close(self) -> None:
        self.sock.close()


def start_vehicle(station_port: int, *extra: str, sysid: int = SYSID) -> subprocess.Popen:
    """A standalone `mqs vehicle` talking to a station at `station_port` (the third-party
    station tests share it)."""
    vehicle_port = free_udp_ports(1)[0]
    cmd = [sys.executable, "-m", "gcs", "vehicle", "--sysid", str(sysid), "--standalone"]
    cmd += ["--port", str(vehicle_port), "--gcs", f"127.0.0.1:{station_port}"]
    cmd += ["--speedup", str(SPEEDUP), *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.stderr.read().decode(errors="replace") if proc.stderr else ""


def is_hb(m, armed: bool, mode: int) -> bool:
    if m.get_type() != "HEARTBEAT":
        return False
    return bool(m.base_mode & common.MAV_MODE_FLAG_SAFETY_ARMED) == armed and (
        m.custom_mode == mode
    )


def near(m, n: float, e: float, d: float, tol: float) -> bool:
    if m.get_type() != "LOCAL_POSITION_NED":
        return False
    return abs(m.x - n) < tol and abs(m.y - e) < tol and abs(m.z - d) < tol


@pytest.fixture
def unsigned():
    port = free_udp_ports(1)[0]
    st = Station(port)
    proc = start_vehicle(port, "--no-signing", "--start", "2,-1,0")
    try:
        yield st, proc
    finally:
        st.close()
        stop(proc)


def test_a_common_xml_station_flies_a_standalone_vehicle(unsigned) -> None:
    st, proc = unsigned
    hb = st.until(lambda m: m.get_type() == "HEARTBEAT", 30.0, "HEARTBEAT")
    assert hb.type == common.MAV_TYPE_QUADROTOR and hb.autopilot == common.MAV_AUTOPILOT_GENERIC
    assert is_hb(hb, armed=False, mode=CUSTOM_HOLD)
    assert hb.system_status == common.MAV_STATE_STANDBY
    # landed: on the ground at its start (ENU 2, -1 → NED north -1, east 2), not falling
    lpn = st.until(lambda m: m.get_type() == "LOCAL_POSITION_NED", 5.0, "LOCAL_POSITION_NED")
    assert (lpn.x, lpn.y, lpn.z, lpn.vz) == (-1.0, 2.0, 0.0, 0.0)
    st.until(lambda m: m.get_type() == "ATTITUDE", 5.0, "ATTITUDE")
    gpi = st.until(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 5.0, "GLOBAL_POSITION_INT")
    assert gpi.relative_alt == 0 and gpi.alt == 488_000  # the default origin's altitude

    takeoff = common.MAV_CMD_NAV_TAKEOFF
    st.command(takeoff, 0, 0, 0, float("nan"), 0, 0, 3.0, expect=common.MAV_RESULT_DENIED)
    st.command(
        common.MAV_CMD_DO_SET_MODE,
        common.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        CUSTOM_GUIDED,
        expect=common.MAV_RESULT_ACCEPTED,
    )
    st.command(common.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=common.MAV_RESULT_ACCEPTED)
    st.until(lambda m: is_hb(m, armed=True, mode=CUSTOM_GUIDED), 5.0, "armed GUIDED HEARTBEAT")
    st.command(common.MAV_CMD_DO_REPOSITION, expect=common.MAV_RESULT_UNSUPPORTED)
    st.command(takeoff, 0, 0, 0, float("nan"), 0, 0, 3.0, expect=common.MAV_RESULT_ACCEPTED)
    st.until(lambda m: near(m, -1.0, 2.0, -3.0, 0.05), 20.0, "LOCAL_POSITION_NED at 3 m")

    # position only (type_mask ignores velocity, acceleration, yaw, yaw rate), LOCAL_NED
    mask = 0b1101_1111_1000
    goto = common.MAVLink_set_position_target_local_ned_message(
        0, SYSID, 1, common.MAV_FRAME_LOCAL_NED, mask, 3.0, 1.5, -4.0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    t0 = time.monotonic()
    st.send(goto)
    st.until(lambda m: near(m, 3.0, 1.5, -4.0, 0.02), 20.0, "LOCAL_POSITION_NED at the target")
    assert time.monotonic() - t0 < 20.0
    # an offset in the body frame: 1 m forward of the heading (ENU east = NED yaw π/2)
    step = common.MAVLink_set_position_target_local_ned_message(
        0, SYSID, 1, common.MAV_FRAME_BODY_OFFSET_NED, mask, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    st.send(step)
    st.until(lambda m: near(m, 3.0, 2.5, -4.0, 0.02), 20.0, "the body-offset target")
    st.poll(0.3)
    gpi = st.last["GLOBAL_POSITION_INT"]
    assert abs(gpi.relative_alt - 4000) < 30
    assert proc.poll() is None


def landed_state(m, state: int) -> bool:
    return m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == state


def test_standard_commands_alone_take_off_go_to_a_location_and_land(unsigned) -> None:
    """What a station without custom modes sends (MAVSDK on a GENERIC autopilot): arm and
    NAV_TAKEOFF in HOLD, DO_REPOSITION as COMMAND_INT with CHANGE_MODE, NAV_LAND; the vehicle
    lands, disarms and is back in HOLD. Every COMMAND_INT is answered (they went unanswered)."""
    st, proc = unsigned
    ok, denied = common.MAV_RESULT_ACCEPTED, common.MAV_RESULT_DENIED
    st.until(lambda m: is_hb(m, armed=False, mode=CUSTOM_HOLD), 30.0, "HOLD HEARTBEAT")
    st.until(lambda m: landed_state(m, common.MAV_LANDED_STATE_ON_GROUND), 5.0, "ON_GROUND")
    nan, rel = float("nan"), common.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    roi = common.MAV_CMD_DO_SET_ROI_LOCATION
    st.command_int(roi, rel, (0, 0, 0, 0), (0, 0, 0.0), expect=common.MAV_RESULT_UNSUPPORTED)
    # from (2, -1) at 1.5 m; 5 m high, so that LAND lasts 2 s wall (10 s sim) and a HEARTBEAT
    # (1 Hz wall) falls inside
    lat, lon, _ = geodetic_from_enu(DEFAULT_ORIGIN, [3.0, -0.5, 5.0])
    target = (int(round(lat * 1e7)), int(round(lon * 1e7)), 5.0)
    reposition = common.MAV_CMD_DO_REPOSITION
    change_mode = common.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    st.command_int(reposition, rel, (nan, change_mode, nan, nan), target, expect=denied)  # landed

    st.command(common.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=ok)
    st.command(common.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, 1.5, expect=ok)
    st.until(lambda m: near(m, -1.0, 2.0, -1.5, 0.05), 20.0, "LOCAL_POSITION_NED at 1.5 m")
    st.until(lambda m: landed_state(m, common.MAV_LANDED_STATE_IN_AIR), 5.0, "IN_AIR")
    assert is_hb(st.last["HEARTBEAT"], armed=True, mode=CUSTOM_HOLD)
    st.command_int(reposition, rel, (nan, 0, nan, nan), target, expect=denied)  # HOLD, no flag
    st.command_int(reposition, rel, (nan, change_mode, nan, nan), target, expect=ok)
    st.until(lambda m: is_hb(m, armed=True, mode=CUSTOM_GUIDED), 5.0, "GUIDED HEARTBEAT")
    st.until(lambda m: near(m, -0.5, 3.0, -5.0, 0.03), 20.0, "LOCAL_POSITION_NED at the target")

    st.command(common.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan, expect=ok)
    st.until(lambda m: landed_state(m, common.MAV_LANDED_STATE_LANDING), 5.0, "LANDING")
    st.until(lambda m: is_hb(m, armed=True, mode=CUSTOM_LAND), 5.0, "LAND HEARTBEAT")
    st.until(lambda m: is_hb(m, armed=False, mode=CUSTOM_HOLD), 20.0, "disarmed HOLD HEARTBEAT")
    st.until(lambda m: landed_state(m, common.MAV_LANDED_STATE_ON_GROUND), 5.0, "ON_GROUND")
    lpn = st.until(lambda m: m.get_type() == "LOCAL_POSITION_NED", 5.0, "LOCAL_POSITION_NED")
    assert lpn.z == 0.0 and abs(lpn.x + 0.5) < 0.03 and abs(lpn.y - 3.0) < 0.03
    assert proc.poll() is None


def test_the_plain_set_mode_message_switches_modes_and_is_acked_like_ardupilot(unsigned) -> None:
    st, _ = unsigned
    st.until(lambda m: is_hb(m, armed=False, mode=CUSTOM_HOLD), 30.0, "HOLD HEARTBEAT")
    set_mode_id = common.MAVLINK_MSG_ID_SET_MODE

    def set_mode(custom: int, expect: int) -> None:
        st.send(common.MAVLink_set_mode_message(SYSID, common.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                custom))  # fmt: skip
        ack = st.until(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == set_mode_id, 5.0, "ack"
        )
        assert ack.result == expect

    set_mode(CUSTOM_GUIDED, common.MAV_RESULT_ACCEPTED)
    st.until(lambda m: is_hb(m, armed=False, mode=CUSTOM_GUIDED), 5.0, "GUIDED HEARTBEAT")
    set_mode(99, common.MAV_RESULT_DENIED)  # no such mode: refused, the mode stays
    st.poll(1.2)
    assert st.last["HEARTBEAT"].custom_mode == CUSTOM_GUIDED
    set_mode(CUSTOM_HOLD, common.MAV_RESULT_ACCEPTED)
    st.until(lambda m: is_hb(m, armed=False, mode=CUSTOM_HOLD), 5.0, "HOLD HEARTBEAT again")


def test_signed_vehicle_obeys_only_signed_commands() -> None:
    key = SigningKey.generate()
    port = free_udp_ports(1)[0]
    signed, plain = Station(port, key), None
    env_key = {"MQS_SIGNING_KEY": key.to_hex()}
    os.environ.update(env_key)
    try:
        proc = start_vehicle(port)
    finally:
        del os.environ["MQS_SIGNING_KEY"]
    try:
        signed.until(lambda m: m.get_type() == "HEARTBEAT", 30.0, "signed HEARTBEAT")
        plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        unsigned_mav = common.MAVLink(None, 255, 190)
        arm = common.MAVLink_command_long_message(
            SYSID, 1, common.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
        plain.sendto(arm.pack(unsigned_mav), signed.vehicle)
        # no ACK reaches the unsigned sender's socket, and the vehicle stays disarmed
        plain.settimeout(1.0)
        with pytest.raises(TimeoutError):
            plain.recvfrom(65535)
        signed.until(lambda m: is_hb(m, armed=False, mode=CUSTOM_HOLD), 5.0, "disarmed HEARTBEAT")
        signed.command(common.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=common.MAV_RESULT_ACCEPTED)
        signed.until(lambda m: is_hb(m, armed=True, mode=CUSTOM_HOLD), 5.0, "armed HEARTBEAT")
    finally:
        signed.close()
        if plain is not None:
            plain.close()
        stop(proc)


@pytest.mark.slow
def test_a_cold_compile_cache_never_silences_the_heartbeat(tmp_path) -> None:
    """#23 item 16: on a fresh install the first DO_SET_MODE compiled the controller and the
    vehicle sent no HEARTBEAT for ~10 s (MAVProxy: "link 1 down"). With an empty numba cache,
    the vehicle compiles before it talks: from its first heartbeat on, none is more than 1.5 s
    after the one before, through arming, GUIDED and a climb."""
    port = free_udp_ports(1)[0]
    st = Station(port)
    env_cache = {"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}  # nothing compiled yet
    vehicle_port = free_udp_ports(1)[0]
    cmd = [sys.executable, "-m", "gcs", "vehicle", "--sysid", str(SYSID), "--standalone"]
    cmd += ["--port", str(vehicle_port), "--gcs", f"127.0.0.1:{port}", "--no-signing"]
    env = dict(os.environ, PYTHONUNBUFFERED="1", **env_cache)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        st.until(lambda m: m.get_type() == "HEARTBEAT", 120.0, "the first HEARTBEAT")
        beats = [time.monotonic()]
        st.command(common.MAV_CMD_DO_SET_MODE, common.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                   CUSTOM_GUIDED)  # fmt: skip
        st.command(common.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        st.command(common.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
        end = time.monotonic() + 6.0
        while time.monotonic() < end:
            beats += [time.monotonic() for m in st.poll(0.05) if m.get_type() == "HEARTBEAT"]
        gaps = np.diff(beats)
        assert len(beats) >= 6 and gaps.max() < 1.5, gaps
    finally:
        st.close()
        stop(proc)


def test_what_stock_stations_ask_at_connect_is_answered_and_heartbeats_are_quiet(unsigned):
    """#23 item 17: MAVProxy, QGroundControl and MAVSDK ask for HOME_POSITION,
    AUTOPILOT_VERSION and SYS_STATUS at connect and send their own HEARTBEAT every second;
    the vehicle answered 'not supported' and printed a refusal a second."""
    st, proc = unsigned
    st.until(lambda m: m.get_type() == "HEARTBEAT", 30.0, "HEARTBEAT")
    asks = [
        ((common.MAV_CMD_REQUEST_MESSAGE, common.MAVLINK_MSG_ID_HOME_POSITION), "HOME_POSITION"),
        ((common.MAV_CMD_REQUEST_MESSAGE, common.MAVLINK_MSG_ID_SYS_STATUS), "SYS_STATUS"),
        ((common.MAV_CMD_GET_HOME_POSITION,), "HOME_POSITION"),
        ((common.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1), "AUTOPILOT_VERSION"),
    ]
    for (command, *params), name in asks:
        st.last.pop(name, None)
        st.command(command, *params, expect=common.MAV_RESULT_ACCEPTED)
        got = st.last.get(name) or st.until(lambda m, n=name: m.get_type() == n, 5.0, name)
        assert got.get_type() == name
    home = st.last["HOME_POSITION"]
    assert (home.latitude, home.longitude) == (473977420, 85455940)  # the default --origin
    caps = st.last["AUTOPILOT_VERSION"].capabilities
    assert (
        caps & common.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and st.last["AUTOPILOT_VERSION"].uid == SYSID
    )
    st.command(common.MAV_CMD_REQUEST_MESSAGE, 9999, expect=common.MAV_RESULT_UNSUPPORTED)
    for _ in range(3):  # a station's heartbeat, and a request repeated
        st.send(common.MAVLink_heartbeat_message(common.MAV_TYPE_GCS, common.MAV_AUTOPILOT_INVALID,
                                                 0, 0, 0, 3))  # fmt: skip
        st.command(common.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000,
                   expect=common.MAV_RESULT_UNSUPPORTED)  # fmt: skip
    err = stop(proc)
    assert "refused HEARTBEAT" not in err, err
    assert err.count("refused COMMAND_LONG") == 1, err  # SET_MESSAGE_INTERVAL, said once
