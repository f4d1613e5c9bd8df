"""The batch decoders' rules for one frame, compiled: what `codec.decode_relative_records` and
`codec.decode_leader_records` accept and the values they give, row by row.

One copy of each rule, called by the codec's array decoders and, inside its own compiled pass,
by the lockstep fusion center (`gcs.sitl.step_kernels`). A row is read from a full payload
(zeros put back) copied into an aligned scratch buffer; field offsets come from the generated
classes (`frame_kernels.record_dtype`). Every float field is float32 on the wire; NED → ENU is
(e, n, −d); a value beyond its order's limit, or NaN, refuses the row, as the exact decoders
refuse it (tests/test_wire_batch.py holds both ways equal).

Outbound, `fill_swarm_step` is `codec.swarm_step_rows`' fill: every vehicle's setpoint, its
companion and ODOMETRY payloads of a step, the bytes the generated ``pack`` writes
(tests/test_wire_swarm_step.py); a value the codec's checks refuse sends the caller there.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mavwire import domain
from mavwire.frame_kernels import record_dtype
from mavwire.generated import mqs as mav

MAX_T_US = np.uint64(domain.MAX_T_US)  # the largest time a domain type takes
SCRATCH_WORDS = 16  # 128 bytes: the largest payload read here is 58


def _at(cls: type, name: str) -> int:
    return record_dtype(cls).fields[name][1]


_REL = mav.MAVLink_mqs_relative_state_message
REL_SIZE = _REL.unpacker.size
REL_TIME = _at(_REL, "time_usec") // 8
REL_NBR = _at(_REL, "neighbour_sysid")
REL_ORDERS = _at(_REL, "valid_orders")
# float32 index of each order's 3-vector: position, velocity, acceleration, jerk
REL_ORDER_AT = np.array([_at(_REL, f) // 4 for f in ("pos_ned", "vel_ned", "acc_ned", "jerk_ned")])

_LPN = mav.MAVLink_local_position_ned_message
_HI = mav.MAVLink_mqs_leader_higher_order_message
LPN_SIZE, HI_SIZE = _LPN.unpacker.size, _HI.unpacker.size
LPN_MS = _at(_LPN, "time_boot_ms") // 4
HI_TIME = _at(_HI, "time_usec") // 8
HI_ORDERS = _at(_HI, "valid_orders")
# position and velocity in LOCAL_POSITION_NED (x, y, z and vx, vy, vz lie in a row)
LPN_ORDER_AT = np.array([_at(_LPN, "x") // 4, _at(_LPN, "vx") // 4])
HI_ORDER_AT = np.array([_at(_HI, "acc_ned") // 4, _at(_HI, "jerk_ned") // 4])
_ROWS = [
    (_at(_LPN, a), _at(_LPN, b)) for a, b in (("x", "y"), ("y", "z"), ("vx", "vy"), ("vy", "vz"))
]
if any(b != a + 4 for a, b in _ROWS):  # pragma: no cover - a dialect change would show here
    raise ValueError("LOCAL_POSITION_NED: x, y, z (vx, vy, vz) no longer lie in a row")


def scratch() -> np.ndarray:
    """An aligned buffer a row is copied into (uint64 words)."""
    return np.zeros(SCRATCH_WORDS, dtype=np.uint64)


@njit(cache=True)
def load(payloads, at, size, buf):  # pragma: no cover - compiled
    """Copy one full payload into ``buf`` (uint64 scratch); its byte view."""
    b = buf.view(np.uint8)
    for i in range(size):
        b[i] = payloads[at + i]
    return b


@njit(cache=True)
def _vector(f32, at, lim, values, j):  # pragma: no cover - compiled
    """NED float32 triple at f32[at] into values[j] as ENU; whether within ``lim``."""
    n, e, d = np.float64(f32[at]), np.float64(f32[at + 1]), np.float64(f32[at + 2])
    values[j, 0] = e
    values[j, 1] = n
    values[j, 2] = -d
    return abs(n) <= lim and abs(e) <= lim and abs(d) <= lim  # False for NaN too


@njit(cache=True)
def relative_row(buf, sender, mask, limits, orders, values):  # pragma: no cover - compiled
    """MQS_RELATIVE_STATE in ``buf`` from ``sender``: (ok, neighbour id, t_us), values
    (len(orders), 3) ENU. ok: valid_orders == mask (of ``orders``), those rows within
    ``limits``, sender and neighbour agent ids that differ, a time a domain type takes."""
    b8 = buf.view(np.uint8)
    f32 = buf.view(np.float32)
    t = buf[REL_TIME]
    nbr = np.int64(b8[REL_NBR])
    ok = b8[REL_ORDERS] == mask and 1 <= nbr and nbr != sender and 1 <= sender <= 255
    ok = ok and t <= MAX_T_US
    for j in range(orders.size):
        o = orders[j]
        if not _vector(f32, REL_ORDER_AT[o], limits[o], values, j):
            ok = False
    return ok, nbr, t


@njit(cache=True)
def leader_row(lpn, hi, sender, mask, limits, orders, values):  # pragma: no cover - compiled
    """LOCAL_POSITION_NED in ``lpn`` and its MQS_LEADER_HIGHER_ORDER in ``hi``, both from
    ``sender``: (ok, t_us), values (len(orders), 3) ENU. ok: the companion's valid_orders ==
    mask, time_boot_ms == time_usec // 1000, the measured rows within ``limits``, the sender an
    agent id and a time a domain type takes."""
    l32 = lpn.view(np.uint32)
    lf = lpn.view(np.float32)
    hf = hi.view(np.float32)
    t = hi[HI_TIME]
    ok = hi.view(np.uint8)[HI_ORDERS] == mask and 1 <= sender <= 255 and t <= MAX_T_US
    ok = ok and np.uint64(l32[LPN_MS]) == t // np.uint64(1000)
    for j in range(orders.size):
        o = orders[j]
        if o < 2:
            within = _vector(lf, LPN_ORDER_AT[o], limits[o], values, j)
        else:
            within = _vector(hf, HI_ORDER_AT[o - 2], limits[o], values, j)
        if not within:
            ok = False
    return ok, t


@njit(cache=True)
def relative_rows(raw, sender, mask, limits, orders):  # pragma: no cover - compiled
    """`relative_row` of each record of ``raw`` (contiguous records, uint8)."""
    k = raw.size // REL_SIZE
    ok = np.zeros(k, dtype=np.bool_)
    nbr = np.zeros(k, dtype=np.int64)
    t = np.zeros(k, dtype=np.uint64)
    values = np.zeros((k, orders.size, 3))
    buf = np.zeros(SCRATCH_WORDS, dtype=np.uint64)
    for r in range(k):
        load(raw, r * REL_SIZE, REL_SIZE, buf)
        ok[r], nbr[r], t[r] = relative_row(buf, sender[r], mask, limits, orders, values[r])
    return ok, nbr, t, values


@njit(cache=True)
def leader_rows(lpn_raw, hi_raw, sender, mask, limits, orders):  # pragma: no cover - compiled
    """`leader_row` of each pair of records (contiguous records, uint8)."""
    k = lpn_raw.size // LPN_SIZE
    ok = np.zeros(k, dtype=np.bool_)
    t = np.zeros(k, dtype=np.uint64)
    values = np.zeros((k, orders.size, 3))
    lpn = np.zeros(SCRATCH_WORDS, dtype=np.uint64)
    hi = np.zeros(SCRATCH_WORDS, dtype=np.uint64)
    for r in range(k):
        load(lpn_raw, r * LPN_SIZE, LPN_SIZE, lpn)
        load(hi_raw, r * HI_SIZE, HI_SIZE, hi)
        ok[r], t[r] = leader_row(lpn, hi, sender[r], mask, limits, orders, values[r])
    return ok, t, values


# --- a fusion-center step's outbound payloads --------------------------------------------


@njit(cache=True)
def _put_f32(row, at, value, f, fb):  # pragma: no cover - compiled
    f[0] = np.float32(value)  # pymavlink's struct "f": round to nearest even
    for i in range(4):
        row[at + i] = fb[i]


@njit(cache=True)
def _put_uint(row, at, value, n_bytes):  # pragma: no cover - compiled
    for i in range(n_bytes):
        row[at + i] = (value >> (8 * i)) & 0xFF


@njit(cache=True)
def _ned(row, at, v, lim, f, fb):  # pragma: no cover - compiled
    """ENU 3-vector ``v`` into NED float32 at row[at]; whether within ``lim``."""
    x, y, z = v[0], v[1], v[2]
    _put_f32(row, at, y, f, fb)
    _put_f32(row, at + 4, x, f, fb)
    _put_f32(row, at + 8, -z, f, fb)
    return abs(x) <= lim and abs(y) <= lim and abs(z) <= lim  # False for NaN too


@njit(cache=True)
def fill_swarm_step(
    out, template, at, cov_at, t_us, ms, ids, ref, pos, vel, pos_var, vel_var, limits
):  # pragma: no cover - compiled
    """Every vehicle's row (out[k], uint8) of a step's datagram: ``template`` (the fields that
    never change), then time, target, setpoint orders 0..4 and own position and velocity in
    NED and the variances (permuted) as float32, at the byte offsets ``at`` (see
    `codec.SwarmStepLayout`). False as soon as a value is one the codec's checks refuse or
    float32 cannot hold (the caller takes the codec's checked way)."""
    f = np.zeros(1, dtype=np.float32)
    fb = f.view(np.uint8)
    spt_ms, spt_x, spt_id, sho_t, sho_jerk, sho_id, od_t, od_x, od_v, od_pcov, od_vcov = at
    for k in range(ids.size):
        row = out[k]
        row[:] = template
        _put_uint(row, spt_ms, ms, 4)
        _put_uint(row, sho_t, t_us, 8)
        _put_uint(row, od_t, t_us, 8)
        row[spt_id] = ids[k]
        row[sho_id] = ids[k]
        ok = True
        for o in range(5):
            dst = spt_x + 12 * o if o < 3 else sho_jerk + 12 * (o - 3)
            ok &= _ned(row, dst, ref[k, o], limits[o], f, fb)
        ok &= _ned(row, od_x, pos[k], limits[0], f, fb)
        ok &= _ned(row, od_v, vel[k], limits[1], f, fb)
        for var, base in ((pos_var[k], od_pcov), (vel_var[k], od_vcov)):
            for c in range(3):
                v = var[(1, 0, 2)[c]]  # a variance has no sign: NED is a permutation
                _put_f32(row, base + cov_at[c], v, f, fb)
                ok &= 0.0 <= v < np.inf and np.isfinite(f[0])  # False for NaN, beyond float32
        if not ok:
            return False
    return True
