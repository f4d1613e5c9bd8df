"""A vehicle process's lockstep step in compiled code, for the fusion center's common datagram.

Each step the fusion center sends a vehicle one datagram, [SET_POSITION_TARGET_LOCAL_NED,
MQS_SETPOINT_HIGHER_ORDER, ODOMETRY, MQS_TICK] (docs/wire.md). When a received batch
(``Link.receive_batch``) is exactly that, in the form the fusion center sends it (from
GCS_SYSID, LOCAL_NED frames, its type_mask and valid_orders, every value within the codec's
limits, the next step), :func:`advance` decodes it from the payload bytes (NED → ENU as
``codec.decode_setpoint`` / ``decode_state_estimate`` do), runs the controller, the disturbance
draw and RK4 (step 4), the true outputs and their reach check, fills the vehicle's truth-board
slot, and senses (step 1) and writes the measurement payloads, in one call; a follower whose
in-neighbours' truth is not all on the board yet senses in :func:`sense_relative` once it is.
The measurement, HEARTBEAT and MQS_TICK_ACK payloads go into one buffer for
``Link.pack_payloads``.

It only recognises the common form: anything else (other frames, frames or masks, a re-sent
tick, values the codec would refuse) returns "not taken" before any generator is advanced or
any state written, and the exact path (``mavwire.inbox.decode_inbound`` and the codec) decides,
with the one copy of the setpoint rules in ``mavwire.codec`` / ``mavwire.domain``. The kernels
call the very kernels of ``numba_backend`` with the vehicle's own generator (numba draws the
same numbers as numpy), so the numbers are the exact path's bit for bit (tests/test_vehicle_
fast_step.py compares states, generators and datagrams on seeded random steps).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mavwire import codec
from mavwire import frame_kernels as fk
from mavwire.domain import MAX_T_US, FlightMode, VehicleStatus
from mavwire.generated import mqs as mav
from mavwire.ids import GCS_SYSID
from mavwire.truth_board import FIELDS, SLOTS, fill_slot, peek_kernel
from vehicle_sim.numba_backend import control_kernel, outputs_kernel, rk4_kernel

SPT = mav.MAVLink_set_position_target_local_ned_message
SHO = mav.MAVLink_mqs_setpoint_higher_order_message
ODOM = mav.MAVLink_odometry_message
TICK = mav.MAVLink_mqs_tick_message
REL = mav.MAVLink_mqs_relative_state_message
LPN = mav.MAVLink_local_position_ned_message
LHO = mav.MAVLink_mqs_leader_higher_order_message
ACK = mav.MAVLink_mqs_tick_ack_message
HEARTBEAT = mav.MAVLink_heartbeat_message

# The byte offsets the kernels read and write, from the generated layouts (fk.record_dtype);
# the kernels take them as an array (L), indexed by these names.
_FIELDS = (
    (SPT, "time_boot_ms"), (SPT, "x"), (SPT, "type_mask"), (SPT, "target_system"),
    (SPT, "coordinate_frame"),
    (SHO, "time_usec"), (SHO, "target_system"), (SHO, "valid_orders"), (SHO, "jerk_ned"),
    (SHO, "snap_ned"),
    (ODOM, "time_usec"), (ODOM, "frame_id"), (ODOM, "child_frame_id"), (ODOM, "x"),
    (ODOM, "vx"), (ODOM, "pose_covariance"), (ODOM, "velocity_covariance"),
    (TICK, "time_usec"), (TICK, "step"), (TICK, "dt_usec"), (TICK, "target_system"),
    (REL, "time_usec"), (REL, "pos_ned"), (REL, "neighbour_sysid"), (REL, "valid_orders"),
    (LPN, "time_boot_ms"), (LPN, "x"),
    (LHO, "time_usec"), (LHO, "valid_orders"), (LHO, "acc_ned"),
    (ACK, "time_usec"), (ACK, "step"),
)  # fmt: skip
(
    SPT_MS, SPT_X, SPT_MASK, SPT_TARGET, SPT_FRAME,
    SHO_T, SHO_TARGET, SHO_VALID, SHO_JERK, SHO_SNAP,
    ODOM_T, ODOM_FRAME, ODOM_CHILD, ODOM_X, ODOM_VX, ODOM_POSE_COV, ODOM_VEL_COV,
    TICK_T, TICK_STEP, TICK_DT, TICK_TARGET,
    REL_T, REL_POS, REL_NBR, REL_VALID,
    LPN_MS, LPN_X,
    LHO_T, LHO_VALID, LHO_ACC,
    ACK_T, ACK_STEP,
) = range(len(_FIELDS))  # fmt: skip


def _offset(cls: type, name: str) -> int:
    return fk.record_dtype(cls).fields[name][1]


def _layout() -> np.ndarray:
    """The offsets array, after checking the runs of float32 the kernels walk through."""
    runs = (  # (class, fields, bytes from one to the next)
        (SPT, ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz"), 4),
        (ODOM, ("x", "y", "z"), 4),
        (ODOM, ("vx", "vy", "vz"), 4),
        (LPN, ("x", "y", "z", "vx", "vy", "vz"), 4),
        (REL, ("pos_ned", "vel_ned", "acc_ned", "jerk_ned"), 12),
        (LHO, ("acc_ned", "jerk_ned"), 12),
    )
    for cls, names, step in runs:
        at = [_offset(cls, n) for n in names]
        if at != list(range(at[0], at[0] + step * len(at), step)):  # pragma: no cover
            raise RuntimeError(f"{cls.msgname}: fields {names} are not one run of float32")
    return np.array([_offset(cls, name) for cls, name in _FIELDS], dtype=np.int64)


FC_STEP_IDS = np.array([SPT.id, SHO.id, ODOM.id, TICK.id], dtype=np.int64)
LAYOUT = np.concatenate([_layout(), FC_STEP_IDS])
#: the codec's limits per derivative order, and of a variance
LIMITS = np.array(codec.ABSURD_LIMIT, dtype=np.float64)
VARIANCE_LIMIT = float(codec.ABSURD_VARIANCE)
#: the setpoint form the fusion center sends (codec.encode_swarm_step_payloads)
SWARM_TYPE_MASK = int(codec._SWARM_TYPE_MASK)
SWARM_HIGHER_ORDERS = int(codec._SWARM_HIGHER_ORDERS)
_COV_DIAG = np.array(codec._COV_DIAG_XYZ, dtype=np.int64)
_MAX_T_US = np.uint64(MAX_T_US)
_MAX_TIME_BOOT_MS = np.uint64(codec.MAX_TIME_BOOT_MS)
_LPN_SIZE, _LHO_SIZE, _REL_SIZE = (c.unpacker.size for c in (LPN, LHO, REL))

# The kernels' constant arguments travel packed (a numba call costs ~0.1 µs per argument):
# integers ``ic``, floats ``fc``, and the state they write in one buffer ``work``.
IC_OWN, IC_SWARM_MASK, IC_HIGHER, IC_MASK, IC_STEPS_HB, IC_LEADER, IC_SNAP_FF = range(7)
IC_ON_BOARD, IC_ROWS, IC_N_ORDERS, IC_ORDERS = 7, 8, 9, 10  # orders from IC_ORDERS on
FC_SIG_D, FC_K_PSI1, FC_K_PSI2, FC_MARGIN, FC_DT, FC_SIG, FC_VAR_LIM = range(7)
FC_LIM, FC_KG, FC_PP = 7, 12, 16  # ABSURD_LIMIT (5), outer-loop gains (4), packed params
W_X, W_REF, W_EST, W_W2, W_TRUTH, W_Z = 0, 14, 29, 35, 39, 51  # x (1, 14), ref (5, 3), ...
L_IDS = len(_FIELDS)  # the layout array ends with the fusion center's four message ids


# --- bytes ----------------------------------------------------------------------------------


@njit(cache=True)
def _f32(b, at):  # pragma: no cover - compiled
    return np.float64(b[at : at + 4].view(np.float32)[0])


@njit(cache=True)
def _u64(b, at):  # pragma: no cover - compiled
    return b[at : at + 8].view(np.uint64)[0]


@njit(cache=True)
def _u32(b, at):  # pragma: no cover - compiled
    return np.uint64(b[at : at + 4].view(np.uint32)[0])


@njit(cache=True)
def _u16(b, at):  # pragma: no cover - compiled
    return np.uint64(b[at : at + 2].view(np.uint16)[0])


@njit(cache=True)
def _put_f32(b, at, v, f, fb):  # pragma: no cover - compiled
    f[0] = v  # float32 rounding, nearest-even: what struct's 'f' and numpy's cast give
    b[at : at + 4] = fb


@njit(cache=True)
def _put_u64(b, at, v, u, ub):  # pragma: no cover - compiled
    u[0] = v
    b[at : at + 8] = ub


@njit(cache=True)
def _put_u32(b, at, v, u, ub):  # pragma: no cover - compiled
    u[0] = v
    b[at : at + 4] = ub[:4]  # little-endian: the low four bytes


@njit(cache=True)
def _put_ned(b, at, enu, f, fb):  # pragma: no cover - compiled
    """An ENU 3-vector as the wire's NED float32 triple (n, e, d) = (y, x, −z)."""
    _put_f32(b, at, enu[1], f, fb)
    _put_f32(b, at + 4, enu[0], f, fb)
    _put_f32(b, at + 8, -enu[2], f, fb)


@njit(cache=True)
def _ned_ok(b, at, lim):  # pragma: no cover - compiled
    for a in range(3):
        if not abs(_f32(b, at + 4 * a)) <= lim:  # False for NaN too
            return False
    return True


@njit(cache=True)
def _enu(b, at, out, o):  # pragma: no cover - compiled
    """out[o] = the NED float32 triple at ``at`` in ENU, as the codec's decoders swap it."""
    out[o, 0] = _f32(b, at + 4)
    out[o, 1] = _f32(b, at)
    out[o, 2] = -_f32(b, at + 8)


# --- the fusion center's datagram -------------------------------------------------------------


@njit(cache=True)
def _decode(table, pl, L, ic, fc, prev_step, ref, est):  # pragma: no cover - compiled
    """(step, t_us) of the tick, with ref (5, 3) and est (pos, vel) (2, 3) in ENU, or step −1
    if the batch is not exactly the fusion center's common datagram for the next step."""
    own_id, swarm_mask, higher = ic[IC_OWN], ic[IC_SWARM_MASK], ic[IC_HIGHER]
    lim = fc[FC_LIM : FC_LIM + 5]
    var_lim = fc[FC_VAR_LIM]
    if table.shape[0] != 4 or prev_step < 0:
        return -1, 0
    for r in range(4):
        if table[r, fk.MSGID] != L[L_IDS + r] or table[r, fk.SYSID] != GCS_SYSID:
            return -1, 0
        if table[r, fk.ADDR] != table[0, fk.ADDR]:  # the companion pairs within one sender
            return -1, 0
    s = table[0, fk.PAYLOAD_AT]
    h = table[1, fk.PAYLOAD_AT]
    o = table[2, fk.PAYLOAD_AT]
    t = table[3, fk.PAYLOAD_AT]
    own = np.uint64(own_id)
    local_ned = np.uint64(mav.MAV_FRAME_LOCAL_NED)
    # SET_POSITION_TARGET_LOCAL_NED + its companion (codec.decode_setpoint, LOCAL_NED)
    if np.uint64(pl[s + L[SPT_FRAME]]) != local_ned or np.uint64(pl[s + L[SPT_TARGET]]) != own:
        return -1, 0
    if _u16(pl, s + L[SPT_MASK]) != np.uint64(swarm_mask):
        return -1, 0
    if np.uint64(pl[h + L[SHO_TARGET]]) != own:
        return -1, 0
    if np.uint64(pl[h + L[SHO_VALID]]) != np.uint64(higher):
        return -1, 0
    sp_t = _u64(pl, h + L[SHO_T])
    if sp_t > _MAX_T_US or sp_t // np.uint64(1000) != _u32(pl, s + L[SPT_MS]):
        return -1, 0
    for order in range(3):
        if not _ned_ok(pl, s + L[SPT_X] + 12 * order, lim[order]):
            return -1, 0
    if not (_ned_ok(pl, h + L[SHO_JERK], lim[3]) and _ned_ok(pl, h + L[SHO_SNAP], lim[4])):
        return -1, 0
    # ODOMETRY (codec.decode_state_estimate)
    if np.uint64(pl[o + L[ODOM_FRAME]]) != local_ned:
        return -1, 0
    if np.uint64(pl[o + L[ODOM_CHILD]]) != local_ned or _u64(pl, o + L[ODOM_T]) > _MAX_T_US:
        return -1, 0
    if not (_ned_ok(pl, o + L[ODOM_X], lim[0]) and _ned_ok(pl, o + L[ODOM_VX], lim[1])):
        return -1, 0
    for cov in (ODOM_POSE_COV, ODOM_VEL_COV):
        for i in _COV_DIAG:
            v = _f32(pl, o + L[cov] + 4 * i)
            if not (0.0 <= v <= var_lim):  # False for NaN too
                return -1, 0
    # MQS_TICK (codec.decode_tick), for this vehicle, the next step
    target = np.uint64(pl[t + L[TICK_TARGET]])
    if target != np.uint64(0) and target != own:
        return -1, 0
    tick_t = _u64(pl, t + L[TICK_T])
    step = _u32(pl, t + L[TICK_STEP])
    dt = _u32(pl, t + L[TICK_DT])
    if tick_t > _MAX_T_US or dt == np.uint64(0) or tick_t != step * dt:
        return -1, 0
    if np.int64(step) != prev_step + 1:
        return -1, 0
    # an answer for the step being flown; one valid earlier (a [latency] run) is carried to
    # now by the exact path
    answer_t = np.uint64(prev_step) * dt
    if sp_t != answer_t or _u64(pl, o + L[ODOM_T]) != answer_t:
        return -1, 0
    for order in range(3):
        _enu(pl, s + L[SPT_X] + 12 * order, ref, order)
    _enu(pl, h + L[SHO_JERK], ref, 3)
    _enu(pl, h + L[SHO_SNAP], ref, 4)
    _enu(pl, o + L[ODOM_X], est, 0)
    _enu(pl, o + L[ODOM_VX], est, 1)
    return np.int64(step), np.int64(tick_t)


# --- outgoing payloads ------------------------------------------------------------------------


@njit(cache=True)
def _tail(buf, at, L, hb, with_hb, step, t_us, u, ub):  # pragma: no cover - compiled
    """[HEARTBEAT (if with_hb),] MQS_TICK_ACK payloads from ``at``."""
    if with_hb:
        buf[at : at + hb.size] = hb
        at += hb.size
    _put_u64(buf, at + L[ACK_T], np.uint64(t_us), u, ub)
    _put_u32(buf, at + L[ACK_STEP], np.uint64(step), u, ub)


@njit(cache=True)
def _wire(v):  # pragma: no cover - compiled
    """float32 rounding, as codec.to_wire_precision."""
    return np.float64(np.float32(v))


@njit(cache=True)
def _full_ok(z, orders, lim):  # pragma: no cover - compiled
    for k in range(orders.size):
        for r in range(z.shape[1]):
            for a in range(3):
                if not abs(z[k, r, a]) <= lim[orders[k]]:
                    return False
    return True


@njit(cache=True)
def _leader_payloads(buf, L, z, orders, mask, t_us, f, fb, u, ub):  # pragma: no cover
    """LOCAL_POSITION_NED + MQS_LEADER_HIGHER_ORDER (codec.encode_leader_measurement_payloads):
    unmeasured orders travel as zeros."""
    full = np.zeros((4, 3))
    for k in range(orders.size):
        full[orders[k]] = z[k, 0]
    _put_u32(buf, L[LPN_MS], np.uint64(t_us // 1000), u, ub)
    _put_ned(buf, L[LPN_X], full[0], f, fb)
    _put_ned(buf, L[LPN_X] + 12, full[1], f, fb)
    at = _LPN_SIZE
    _put_u64(buf, at + L[LHO_T], np.uint64(t_us), u, ub)
    buf[at + L[LHO_VALID]] = mask
    _put_ned(buf, at + L[LHO_ACC], full[2], f, fb)
    _put_ned(buf, at + L[LHO_ACC] + 12, full[3], f, fb)
    return at + _LHO_SIZE


@njit(cache=True)
def sense_relative(work, nbr, nbr_ids, rngs, L, ic, fc, buf, hb, with_hb, step, t_us):
    # pragma: no cover - compiled
    """A follower's step 1 (onboard.sense) against its in-neighbours' truth nbr (k, 4, 3), and
    its MQS_RELATIVE_STATE payloads (codec.encode_relative_payloads) + HEARTBEAT (if with_hb) +
    MQS_TICK_ACK into buf: True, or False when the measurement (W_Z, (len(orders), k, 3)) is
    beyond what the codec encodes (the exact encoder refuses it)."""
    rng = rngs[0]
    k_n = nbr.shape[0]
    orders = ic[IC_ORDERS : IC_ORDERS + ic[IC_N_ORDERS]]
    truth = work[W_TRUTH : W_TRUTH + 12].reshape((4, 3))
    z = work[W_Z : W_Z + 3 * k_n * orders.size].reshape((orders.size, k_n, 3))
    sig = fc[FC_SIG]
    for k in range(orders.size):
        o = orders[k]
        for r in range(k_n):
            for a in range(3):
                rel = _wire(nbr[r, o, a]) - _wire(truth[o, a])
                z[k, r, a] = _wire(rel + sig * rng.standard_normal())
    if not _full_ok(z, orders, fc[FC_LIM : FC_LIM + 5]):
        return False
    f = np.empty(1, dtype=np.float32)
    fb = f.view(np.uint8)
    u = np.empty(1, dtype=np.uint64)
    ub = u.view(np.uint8)
    size = _REL_SIZE
    full = np.zeros((4, 3))
    mask = ic[IC_MASK]
    for r in range(k_n):
        at = r * size
        for k in range(orders.size):
            full[orders[k]] = z[k, r]
        _put_u64(buf, at + L[REL_T], np.uint64(t_us), u, ub)
        for o in range(4):
            _put_ned(buf, at + L[REL_POS] + 12 * o, full[o], f, fb)
        buf[at + L[REL_NBR]] = nbr_ids[r]
        buf[at + L[REL_VALID]] = mask
    _tail(buf, k_n * size, L, hb, with_hb, step, t_us, u, ub)
    return True


@njit(cache=True)
def advance(
    table, pl, prev_step, x, rotor_t_us, hb, L, ic, fc, work, rngs, buf, rows, nbr, nbr_ids,
    present, try_sense,
):  # fmt: skip  # pragma: no cover - compiled
    """One lockstep step from the fusion center's common datagram: (status, step, t_us,
    with_hb). Status 0: not the common form, nothing done. Otherwise ``work`` holds the decoded
    setpoint (W_REF) and estimate (W_EST), the next state (W_X), its ω² (W_W2) and outputs
    (W_TRUTH), and: status 2, the outputs are beyond the wire's reach (nothing sensed); status
    1, the step is sensed (W_Z) and its payloads, the HEARTBEAT (every IC_STEPS_HB steps) and
    the MQS_TICK_ACK are in buf; status 3, sensed, but beyond what the codec encodes (the exact
    encoder refuses it); status 4, a follower whose in-neighbours' truth is not all on the
    board yet (those in are in nbr / present): wait for the rest, then sense_relative. A
    follower senses here when ``try_sense`` and every in-neighbour's slot holds the step. On a
    board (IC_ON_BOARD, the board's ``rows``), the vehicle's slot of the step is filled (with
    the ω² of the control step at ``rotor_t_us``) unless status 2: publish it next."""
    ref = work[W_REF : W_REF + 15].reshape((5, 3))
    est = work[W_EST : W_EST + 6].reshape((2, 3))
    ref_new = np.empty((5, 3))
    est_new = np.empty((2, 3))
    step, t_us = _decode(table, pl, L, ic, fc, prev_step, ref_new, est_new)
    if step < 0:
        return 0, 0, 0, False
    ref[:] = ref_new
    est[:] = est_new
    rng = rngs[0]
    pp = fc[FC_PP:]
    lim = fc[FC_LIM : FC_LIM + 5]
    # step 4 of the previous step: controller, disturbance draw, RK4 (onboard.act)
    u_tilde, _, _, _, w2, _, _ = control_kernel(
        x, ref.reshape((1, 5, 3)), est[0:1], est[1:2], pp, fc[FC_KG : FC_KG + 4],
        fc[FC_K_PSI1], fc[FC_K_PSI2], ic[IC_SNAP_FF] != 0, fc[FC_MARGIN],
    )  # fmt: skip
    dist = np.empty((1, 3))
    for a in range(3):
        dist[0, a] = fc[FC_SIG_D] * rng.standard_normal()
    x_out = work[W_X : W_X + 14].reshape((1, 14))
    x_out[:] = rk4_kernel(x, u_tilde, pp, dist, True, fc[FC_DT], 1)
    w2_out = work[W_W2 : W_W2 + 4]
    w2_out[:] = w2[0]
    truth = work[W_TRUTH : W_TRUTH + 12].reshape((4, 3))
    truth[:] = outputs_kernel(x_out, pp)[0]
    for o in range(4):
        for a in range(3):
            if not abs(truth[o, a]) <= lim[o]:  # False for NaN too
                return 2, step, t_us, False
    if ic[IC_ON_BOARD]:
        fill_slot(rows[ic[IC_OWN] - 1], step, truth, rotor_t_us, w2_out, True)
    with_hb = step % ic[IC_STEPS_HB] == 0
    if not ic[IC_LEADER]:
        present[:] = False
        if not try_sense or peek_kernel(rows, nbr_ids, step, nbr, present) < nbr_ids.size:
            return 4, step, t_us, with_hb
        ok = sense_relative(work, nbr, nbr_ids, rngs, L, ic, fc, buf, hb, with_hb, step, t_us)
        return (1 if ok else 3), step, t_us, with_hb
    # step 1: a leader's own orders (onboard.sense; noise (len(orders), 1, 3) in C order)
    orders = ic[IC_ORDERS : IC_ORDERS + ic[IC_N_ORDERS]]
    z = work[W_Z : W_Z + 3 * orders.size].reshape((orders.size, 1, 3))
    sig = fc[FC_SIG]
    for k in range(orders.size):
        for a in range(3):
            noise = sig * rng.standard_normal()
            z[k, 0, a] = _wire(_wire(truth[orders[k], a]) + noise)
    if not _full_ok(z, orders, lim) or np.uint64(t_us // 1000) > _MAX_TIME_BOOT_MS:
        return 3, step, t_us, with_hb
    f = np.empty(1, dtype=np.float32)
    u = np.empty(1, dtype=np.uint64)
    mask = ic[IC_MASK]
    at = _leader_payloads(buf, L, z, orders, mask, t_us, f, f.view(np.uint8), u, u.view(np.uint8))
    _tail(buf, at, L, hb, with_hb, step, t_us, u, u.view(np.uint8))
    return 1, step, t_us, with_hb


# --- one vehicle's bound arguments ------------------------------------------------------------


class VehicleKernels:
    """A vehicle process's buffers and constant arguments for :func:`advance` and
    :func:`sense_relative`, bound once (the generator goes into a typed list once: unboxing a
    Generator costs ~16 µs, a typed list's item nothing).

    Args:
        agent_id, in_neighbour_ids, is_leader: who the vehicle is.
        params, gains, yaw_gains, snap_feedforward, dt_s, orders, measurement_sigma,
        disturbance_sigma_m_s2: as its VehicleConfig.
        rng: the vehicle's generator (advanced by the kernels, as by the exact path).
        steps_per_heartbeat: a HEARTBEAT goes with every step that is a multiple of it.
    """

    def __init__(
        self,
        agent_id: int,
        in_neighbour_ids: tuple[int, ...],
        is_leader: bool,
        params,
        gains,
        yaw_gains,
        snap_feedforward: bool,
        dt_s: float,
        orders: tuple[int, ...],
        measurement_sigma: float,
        disturbance_sigma_m_s2: float,
        rng: np.random.Generator,
        steps_per_heartbeat: int,
    ) -> None:
        from numba import typed

        from vehicle_sim.controller import SingularityTolerance
        from vehicle_sim.numba_backend import pack_params

        self.rngs = typed.List([rng])
        rows = 1 if is_leader else len(in_neighbour_ids)
        n_orders = len(orders)
        self.work = np.zeros(W_Z + 3 * n_orders * rows)
        w = self.work
        # views of work: what advance wrote (the vehicle's state takes them as they are)
        self.x = w[W_X : W_X + 14].reshape(1, 14)
        self.ref = w[W_REF : W_REF + 15].reshape(5, 3)
        self.est = w[W_EST : W_EST + 6].reshape(2, 3)
        self.w2 = w[W_W2 : W_W2 + 4]
        self.truth = w[W_TRUTH : W_TRUTH + 12].reshape(4, 3)
        self.z = w[W_Z:].reshape(n_orders, rows, 3)
        self.nbr = np.empty((rows, 4, 3))
        self.nbr_ids = np.array(in_neighbour_ids, dtype=np.int64)
        self.present = np.zeros(rows, dtype=np.bool_)
        meas = [LPN, LHO] if is_leader else [REL] * rows
        self.buf = np.zeros(sum(c.unpacker.size for c in [*meas, HEARTBEAT, ACK]), np.uint8)
        # the datagram without and with the HEARTBEAT: message ids and payload offsets
        self.msgids, self.offsets = {}, {}
        for with_hb, tail in ((False, [ACK]), (True, [HEARTBEAT, ACK])):
            classes = [*meas, *tail]
            self.msgids[with_hb] = np.array([c.id for c in classes], dtype=np.int64)
            sizes = [c.unpacker.size for c in classes]
            self.offsets[with_hb] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.own_id = agent_id
        mask = sum(1 << o for o in orders)
        self.ic = np.array(
            [agent_id, SWARM_TYPE_MASK, SWARM_HIGHER_ORDERS, mask, steps_per_heartbeat,
             bool(is_leader), bool(snap_feedforward), False, rows, n_orders, *orders],
            dtype=np.int64,
        )  # fmt: skip
        self.fc = np.concatenate(
            [
                [float(disturbance_sigma_m_s2), float(yaw_gains.k_psi1_rate),
                 float(yaw_gains.k_psi2_angle), float(SingularityTolerance().min_margin),
                 float(dt_s), float(measurement_sigma), VARIANCE_LIMIT],
                LIMITS,
                [gains.k1_jerk, gains.k2_acc, gains.k3_vel, gains.k4_pos],
                pack_params(params),
            ]
        ).astype(np.float64)  # fmt: skip
        self._heartbeats: dict[tuple, np.ndarray] = {}
        self.bind_board(None)

    def heartbeat(self, armed: bool, mode: FlightMode) -> np.ndarray:
        """The HEARTBEAT payload ``codec.encode_heartbeat(VehicleStatus(agent_id, armed,
        mode))`` packs, as uint8 (one per armed state and mode, made once)."""
        key = (armed, mode)
        hb = self._heartbeats.get(key)
        if hb is None:
            from mavwire.framing import payload_of

            raw = payload_of(codec.encode_heartbeat(VehicleStatus(self.own_id, armed, mode)))
            hb = self._heartbeats[key] = np.frombuffer(raw, dtype=np.uint8).copy()
        return hb

    def advance(self, table, payloads, prev_step, x, hb, rotor_t_us, try_sense):
        """:func:`advance` with the bound arguments: (status, step, t_us, with_hb)."""
        return advance(
            table, payloads, prev_step, x, rotor_t_us, hb, LAYOUT, self.ic, self.fc, self.work,
            self.rngs, self.buf, self.rows, self.nbr, self.nbr_ids, self.present, try_sense,
        )  # fmt: skip

    def bind_board(self, rows: np.ndarray | None) -> None:
        """Fill the vehicle's truth-board slot and read its in-neighbours' in :meth:`advance`
        (``TruthBoard.all_rows``); None: no more (the board is about to be unmapped)."""
        self.ic[IC_ON_BOARD] = rows is not None
        self.rows = np.zeros((1, SLOTS, FIELDS)) if rows is None else rows

    def sense_relative(self, hb, with_hb, step, t_us) -> bool:
        """:func:`sense_relative` against ``self.nbr`` (all in-neighbours)."""
        return sense_relative(
            self.work, self.nbr, self.nbr_ids, self.rngs, LAYOUT, self.ic, self.fc, self.buf, hb,
            with_hb, step, t_us,
        )  # fmt: skip

    def warm_up(self, x: np.ndarray, board=None) -> None:
        """Call each kernel once on scratch, touching neither the generator nor the state:
        numba loads compiled code on a first call, which must not fall inside a step."""
        hb = self.heartbeat(True, FlightMode.GUIDED)
        no_rows = np.zeros((0, fk.N_COLUMNS), dtype=np.int64)
        self.advance(no_rows, np.zeros(0, dtype=np.uint8), -1, x, hb, 0, False)  # no draw
        sense_relative(
            self.work.copy(), np.empty((0, 4, 3)), self.nbr_ids[:0], self.rngs, LAYOUT, self.ic,
            self.fc, self.buf, hb, False, 0, 0,
        )  # fmt: skip  # no neighbour: no draw
        # the link's framing kernels (mavwire.frame_kernels): pure functions of their arguments
        fk.precompile()
        if board is not None:
            present = np.zeros(self.nbr_ids.size, dtype=np.bool_)
            board.wait_truths_into(self.nbr_ids, -2, self.nbr.copy(), present, 0.0)


def precompile() -> None:
    """Compile the kernels into numba's on-disk cache with the types a vehicle process calls
    them with (the SITL launcher does, before N vehicles would each compile them at once)."""
    from estimator.gains import OuterLoopGains
    from vehicle_sim.controller import YawGains
    from vehicle_sim.params import QuadParams
    from vehicle_sim.state import hover_state

    params = QuadParams()
    for leader, nbrs in ((True, ()), (False, (1, 2))):
        k = VehicleKernels(
            4, nbrs, leader, params, OuterLoopGains(), YawGains(), False, 0.01, (0, 1, 2, 3),
            0.1, 0.1, np.random.default_rng(0), 100,
        )  # fmt: skip
        k.warm_up(hover_state(np.zeros((1, 3)), params))
        rows = np.full((2, SLOTS, FIELDS), -1.0)
        peek_kernel(rows, k.nbr_ids, -2, k.nbr, k.present)
