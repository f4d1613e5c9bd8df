"""A step's MAVLink datagrams for every vehicle at once: the in-process engine's log, fast.

`EngineLogObserver` logs the frames the SITL would put on the wire. Built one at a time through
`mavwire.codec` and pymavlink's `pack`, the ~60 frames of a step cost ~25× the engine's own
step; here each message type's payloads of a step are one numpy record array (the message's
own pymavlink layout), filled with the codec's arithmetic (ENU → NED is a swap and a negation,
float32 rounding is the cast pymavlink's struct packing does), then framed as pymavlink frames
them (MAVLink 2, trailing zeros stripped, CRC-16/MCRF4XX with the message's crc_extra, one
sequence number per frame of each sender). A test holds the bytes equal to the codec path.

Values the codec would refuse (non-finite, beyond its limits, a negative variance) are not
framed here: `frames_ok` says so and the caller takes the codec path, which raises as before.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

from mavwire.codec import _COV_DIAG_ROT, _COV_DIAG_XYZ, ABSURD_LIMIT  # the codec's own layout
from mavwire.frame_kernels import record_dtype
from mavwire.generated import mqs as mav

_NED = [1, 0, 2]  # ENU axis order read as NED (then z negated)


def ned(enu: np.ndarray) -> np.ndarray:
    """ENU → NED on the last axis, exactly as the codec does: (y, x, −z)."""
    out = enu[..., _NED].astype(np.float64)
    out[..., 2] = np.negative(out[..., 2])
    return out


class _Layout:
    def __init__(self, cls: type) -> None:
        self.dtype = record_dtype(cls)
        self.msgid = cls.id
        self.name = cls.msgname
        self.extra = bytes((cls.crc_extra,))
        self.id_bytes = bytes((cls.id & 0xFF, (cls.id >> 8) & 0xFF, cls.id >> 16))

    def empty(self, k: int) -> np.ndarray:
        return np.zeros(k, dtype=self.dtype)


_crc = mav.mcrf4xx  # pymavlink's C CRC-16/MCRF4XX (what its x25crc calls)


def frame(layout: _Layout, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """One unsigned MAVLink 2 frame as pymavlink's `_pack` writes it."""
    payload = payload.rstrip(b"\x00") or payload[:1]  # trailing zeros off, at least one byte
    body = bytes((0xFD, len(payload), 0, 0, seq, sysid, compid)) + layout.id_bytes + payload
    crc = _crc(layout.extra, _crc(body[1:], 0xFFFF))
    return body + bytes((crc & 0xFF, crc >> 8))


def frames(payloads: Sequence[tuple[_Layout, bytes]], seq: int, sysid: int, compid: int) -> bytes:
    """One sender's datagram: `frame` of each (layout, payload), sequence numbers from `seq`."""
    parts = []
    crc, head = _crc, _HEAD.pack
    for layout, payload in payloads:
        p = payload.rstrip(b"\x00") or payload[:1]
        body = head(len(p), 0, 0, seq, sysid, compid) + layout.id_bytes + p
        parts.append(b"\xfd")
        parts.append(body)
        parts.append(crc(layout.extra, crc(body, 0xFFFF)).to_bytes(2, "little"))
        seq = (seq + 1) & 0xFF
    return b"".join(parts)


_HEAD = struct.Struct("<6B")  # a MAVLink 2 header after the magic: len, flags, seq, ids


LPN = _Layout(mav.MAVLink_local_position_ned_message)
LEADER_HI = _Layout(mav.MAVLink_mqs_leader_higher_order_message)
REL = _Layout(mav.MAVLink_mqs_relative_state_message)
ACK = _Layout(mav.MAVLink_mqs_tick_ack_message)
SET_TARGET = _Layout(mav.MAVLink_set_position_target_local_ned_message)
SET_HI = _Layout(mav.MAVLink_mqs_setpoint_higher_order_message)
ODOMETRY = _Layout(mav.MAVLink_odometry_message)
TICK = _Layout(mav.MAVLink_mqs_tick_message)
_SETPOINT_TYPE_MASK = (
    mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
_LIMITS = np.asarray(ABSURD_LIMIT)


def order_limits(orders: Sequence[int]) -> np.ndarray:
    """(len(orders), 1): the codec's largest magnitude per derivative order."""
    return _LIMITS[list(orders)][:, None]


def rows_ok(values: np.ndarray, orders: Sequence[int]) -> bool:
    """The codec's check of rows of derivative orders `orders` (…, len(orders), 3)."""
    return bool((np.abs(values) <= order_limits(orders)).all())  # False for NaN too


def split(records: np.ndarray) -> list[bytes]:
    """Each record's payload bytes."""
    raw, size = records.tobytes(), records.dtype.itemsize
    return [raw[k : k + size] for k in range(0, len(raw), size)]


def full_rows(values: np.ndarray, orders: Sequence[int], n: int) -> np.ndarray:
    """(…, n, 3) with `values[..., k, :]` at row `orders[k]`, zeros elsewhere (the codec's)."""
    out = np.zeros((*values.shape[:-2], n, 3))
    out[..., list(orders), :] = values
    return out


def setpoint_payloads(t_us: int, ref: np.ndarray, compid: int = 1) -> tuple[np.ndarray, ...]:
    """SET_POSITION_TARGET_LOCAL_NED and MQS_SETPOINT_HIGHER_ORDER of every vehicle (agent id
    = index + 1) for `codec.encode_setpoint(Setpoint(id, t_us, ref[i]))`: all orders valid,
    no yaw. ref (N, 5, 3) ENU."""
    n = len(ref)
    r = ned(ref)
    sp, hi = _setpoint_templates(n, compid)
    sp, hi = sp.copy(), hi.copy()
    sp["time_boot_ms"] = t_us // 1000
    for o, names in enumerate((("x", "y", "z"), ("vx", "vy", "vz"), ("afx", "afy", "afz"))):
        for a, name in enumerate(names):
            sp[name] = r[:, o, a]
    hi["time_usec"] = t_us
    hi["jerk_ned"] = r[:, 3]
    hi["snap_ned"] = r[:, 4]
    return sp, hi


def odometry_payloads(
    t_us: int, pos_m: np.ndarray, vel_m_s: np.ndarray, pos_var: np.ndarray, vel_var: np.ndarray
) -> np.ndarray:
    """ODOMETRY of every vehicle as `codec.encode_state_estimate` writes it; arrays (N, 3)."""
    n = len(pos_m)
    od = _odometry_template(n).copy()
    od["time_usec"] = t_us
    p, v = ned(pos_m), ned(vel_m_s)
    for a, name in enumerate("xyz"):
        od[name] = p[:, a]
        od["v" + name] = v[:, a]
    for field, var in (("pose_covariance", pos_var), ("velocity_covariance", vel_var)):
        od[field][:, _COV_XYZ] = var[:, _NED]  # a variance has no sign: permuted only
    return od


_COV_XYZ = list(_COV_DIAG_XYZ)
_TEMPLATES: dict[tuple, np.ndarray] = {}


def _setpoint_templates(n: int, compid: int) -> tuple[np.ndarray, np.ndarray]:
    """The fields of `setpoint_payloads` that do not change from step to step, set once."""
    key = ("setpoint", n, compid)
    if key not in _TEMPLATES:
        sp = SET_TARGET.empty(n)
        sp["target_system"] = np.arange(1, n + 1)
        sp["target_component"] = compid
        sp["coordinate_frame"] = mav.MAV_FRAME_LOCAL_NED
        sp["type_mask"] = _SETPOINT_TYPE_MASK
        hi = SET_HI.empty(n)
        hi["target_system"] = np.arange(1, n + 1)
        hi["target_component"] = compid
        hi["valid_orders"] = (1 << 3) | (1 << 4)
        _TEMPLATES[key] = (sp, hi)
    return _TEMPLATES[key]


def _odometry_template(n: int) -> np.ndarray:
    """The fields of `odometry_payloads` that do not change from step to step, set once."""
    key = ("odometry", n)
    if key not in _TEMPLATES:
        od = ODOMETRY.empty(n)
        od["frame_id"] = mav.MAV_FRAME_LOCAL_NED
        od["child_frame_id"] = mav.MAV_FRAME_LOCAL_NED
        od["q"] = [np.nan, 0.0, 0.0, 0.0]
        for name in ("rollspeed", "pitchspeed", "yawspeed"):
            od[name] = np.nan
        for field in ("pose_covariance", "velocity_covariance"):
            od[field][:, list(_COV_DIAG_ROT)] = np.nan
        od["estimator_type"] = mav.MAV_ESTIMATOR_TYPE_MOCAP
        _TEMPLATES[key] = od
    return _TEMPLATES[key]
