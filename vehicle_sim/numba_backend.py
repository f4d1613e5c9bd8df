"""A compiled (numba) backend for the controller and RK4, mirroring the numpy reference.

Same equations, same operation order, one vehicle per loop iteration; it agrees with
:mod:`vehicle_sim.controller` and :mod:`vehicle_sim.dynamics` to rounding (tests hold it to
1e-12 relative over a whole quintic segment). No fastmath: IEEE semantics, no reassociation.
The numpy modules stay the reference; use this one where the per-call overhead of numpy
dominates (small batches, the in-process engine). The first call compiles (cached on disk).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from vehicle_sim import state as st
from vehicle_sim.controller import ControlOutput, SingularityTolerance, YawGains
from vehicle_sim.errors import ParameterError
from vehicle_sim.params import QuadParams

if TYPE_CHECKING:
    from estimator.gains import OuterLoopGains

# Layout of the packed parameter vector handed to the kernels.
_M, _G, _INV_M, _IXX, _IYY, _IZZ, _INV_IXX, _INV_IYY, _INV_IZZ, _HOVER, _QB, _HBL, _QK = range(13)


@lru_cache(maxsize=64)
def pack_params(params: QuadParams) -> np.ndarray:
    mi = params.mixer_inv
    arr = np.array(
        [
            params.mass_kg,
            params.gravity_m_s2,
            params.inv_mass_1_kg,
            params.ixx_kg_m2,
            params.iyy_kg_m2,
            params.izz_kg_m2,
            params.inv_ixx_1_kg_m2,
            params.inv_iyy_1_kg_m2,
            params.inv_izz_1_kg_m2,
            params.hover_thrust_n,
            mi[0, 0],
            mi[3, 1],
            mi[1, 3],
        ],
        dtype=np.float64,
    )
    arr.setflags(write=False)
    return arr


@njit(cache=True)
def _deriv_one(x, u, pp, d0, d1, d2, out):  # pragma: no cover - compiled
    s_phi = math.sin(x[6])
    s_th = math.sin(x[7])
    s_psi = math.sin(x[8])
    c_phi = math.cos(x[6])
    c_th = math.cos(x[7])
    c_psi = math.cos(x[8])
    wx = x[9]
    wy = x[10]
    wz = x[11]
    p_over_m = x[12] * pp[_INV_M]
    kx = s_th * c_psi * c_phi + s_psi * s_phi
    ky = s_th * s_psi * c_phi - c_psi * s_phi
    kz = c_th * c_phi
    psi_dot = (s_phi * wy + c_phi * wz) / c_th
    ixx = pp[_IXX]
    iyy = pp[_IYY]
    izz = pp[_IZZ]
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    out[3] = p_over_m * kx + d0
    out[4] = p_over_m * ky + d1
    out[5] = (p_over_m * kz - pp[_G]) + d2
    out[6] = wx + s_th * psi_dot
    out[7] = c_phi * wy - s_phi * wz
    out[8] = psi_dot
    out[9] = (u[1] - (izz - iyy) * (wy * wz)) * pp[_INV_IXX]
    out[10] = (u[2] - (ixx - izz) * (wz * wx)) * pp[_INV_IYY]
    out[11] = (u[3] - (iyy - ixx) * (wx * wy)) * pp[_INV_IZZ]
    out[12] = x[13]
    out[13] = u[0]


@njit(cache=True)
def rk4_kernel(x, u, pp, dist, has_dist, dt, substeps):  # pragma: no cover - compiled
    batch = x.shape[0]
    n = x.shape[1]
    out = np.empty_like(x)
    xi = np.empty(n)
    tmp = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    h = dt / substeps
    half = 0.5 * h
    sixth = h / 6.0
    for b in range(batch):
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        if has_dist:
            d0 = dist[b, 0]
            d1 = dist[b, 1]
            d2 = dist[b, 2]
        for j in range(n):
            xi[j] = x[b, j]
        ub = u[b]
        for _ in range(substeps):
            _deriv_one(xi, ub, pp, d0, d1, d2, k1)
            for j in range(n):
                tmp[j] = xi[j] + half * k1[j]
            _deriv_one(tmp, ub, pp, d0, d1, d2, k2)
            for j in range(n):
                tmp[j] = xi[j] + half * k2[j]
            _deriv_one(tmp, ub, pp, d0, d1, d2, k3)
            for j in range(n):
                tmp[j] = xi[j] + h * k3[j]
            _deriv_one(tmp, ub, pp, d0, d1, d2, k4)
            for j in range(n):
                xi[j] = xi[j] + sixth * (((k1[j] + 2.0 * k2[j]) + 2.0 * k3[j]) + k4[j])
        for j in range(n):
            out[b, j] = xi[j]
    return out


@njit(cache=True)
def control_kernel(
    x, ref, fb_pos, fb_vel, pp, kg, k_psi1, k_psi2, snap_ff, min_margin
):  # pragma: no cover - compiled
    batch = x.shape[0]
    u_tilde = np.empty((batch, 4))
    s_out = np.empty((batch, 3))
    u_psi_out = np.empty(batch)
    tt = np.empty((batch, 4))
    w2 = np.empty((batch, 4))
    singular = np.empty(batch, dtype=np.bool_)
    margin_out = np.empty(batch)
    k1 = kg[0]
    k2 = kg[1]
    k3 = kg[2]
    k4 = kg[3]
    m = pp[_M]
    inv_m = pp[_INV_M]
    ixx = pp[_IXX]
    iyy = pp[_IYY]
    izz = pp[_IZZ]
    ib = np.empty(3)
    jb = np.empty(3)
    kb = np.empty(3)
    for b in range(batch):
        s_phi = math.sin(x[b, 6])
        s_th = math.sin(x[b, 7])
        s_psi = math.sin(x[b, 8])
        c_phi = math.cos(x[b, 6])
        c_th = math.cos(x[b, 7])
        c_psi = math.cos(x[b, 8])
        wx = x[b, 9]
        wy = x[b, 10]
        wz = x[b, 11]
        p = x[b, 12]
        p_dot = x[b, 13]
        margin = min(min(abs(c_th), abs(c_phi)), p * (1.0 / pp[_HOVER]))
        sing = not (margin >= min_margin)
        if sing:
            c_th = 1.0
            c_phi = 1.0
            p = pp[_HOVER]
        ib[0] = c_th * c_psi
        ib[1] = c_th * s_psi
        ib[2] = -s_th
        jb[0] = s_th * c_psi * s_phi - s_psi * c_phi
        jb[1] = s_th * s_psi * s_phi + c_psi * c_phi
        jb[2] = c_th * s_phi
        kb[0] = s_th * c_psi * c_phi + s_psi * s_phi
        kb[1] = s_th * s_psi * c_phi - c_psi * s_phi
        kb[2] = c_th * c_phi
        p_over_m = p * inv_m
        pdot_over_m = p_dot * inv_m
        for a in range(3):
            acc = p_over_m * kb[a]
            if a == 2:
                acc = acc - pp[_G]
            jerk = pdot_over_m * kb[a] + p_over_m * (wy * ib[a] - wx * jb[a])
            s_a = (
                k1 * (ref[b, 3, a] - jerk)
                + k2 * (ref[b, 2, a] - acc)
                + k3 * (ref[b, 1, a] - fb_vel[b, a])
                + k4 * (ref[b, 0, a] - fb_pos[b, a])
            )
            if snap_ff:
                s_a = s_a + ref[b, 4, a]
            s_out[b, a] = s_a
        sx = s_out[b, 0]
        sy = s_out[b, 1]
        sz = s_out[b, 2]
        bx = m * (ib[0] * sx + ib[1] * sy + ib[2] * sz)
        by = m * (jb[0] * sx + jb[1] * sy + jb[2] * sz)
        bz = m * (kb[0] * sx + kb[1] * sy + kb[2] * sz)
        u_p = bz + p * (wx * wx + wy * wy)
        inv_p = 1.0 / p
        wdot_x = wz * wy - (by + 2.0 * p_dot * wx) * inv_p
        wdot_y = (bx - 2.0 * p_dot * wy) * inv_p - wz * wx
        psi_dot = (s_phi * wy + c_phi * wz) / c_th
        phi_dot = wx + s_th * psi_dot
        th_dot = c_phi * wy - s_phi * wz
        th_psi = th_dot * psi_dot
        phi_th = phi_dot * th_dot
        phi_psi = phi_dot * psi_dot
        b2_y = -s_phi * phi_th + c_phi * c_th * phi_psi - s_phi * s_th * th_psi
        b2_z = -c_phi * phi_th - s_phi * c_th * phi_psi - c_phi * s_th * th_psi
        u_psi = -k_psi1 * psi_dot - k_psi2 * x[b, 8]
        wdot_z = b2_z + (c_th * u_psi - s_phi * (wdot_y - b2_y)) / c_phi
        u0 = u_p
        u1 = ixx * wdot_x + (izz - iyy) * (wy * wz)
        u2 = iyy * wdot_y + (ixx - izz) * (wz * wx)
        u3 = izz * wdot_z + (iyy - ixx) * (wx * wy)
        thrust = pp[_QB] * p
        yaw = pp[_QK] * u3
        roll = pp[_HBL] * u1
        pitch = pp[_HBL] * u2
        if sing:
            for j in range(4):
                u_tilde[b, j] = 0.0
                tt[b, j] = 0.0
                w2[b, j] = 0.0
            u_psi_out[b] = 0.0
            for a in range(3):
                if not math.isfinite(s_out[b, a]):
                    s_out[b, a] = 0.0
            margin_out[b] = margin if math.isfinite(margin) else 0.0
        else:
            u_tilde[b, 0] = u0
            u_tilde[b, 1] = u1
            u_tilde[b, 2] = u2
            u_tilde[b, 3] = u3
            tt[b, 0] = p
            tt[b, 1] = u1
            tt[b, 2] = u2
            tt[b, 3] = u3
            w2[b, 0] = (thrust - yaw) - pitch
            w2[b, 1] = (thrust + yaw) - roll
            w2[b, 2] = (thrust - yaw) + pitch
            w2[b, 3] = (thrust + yaw) + roll
            u_psi_out[b] = u_psi
            margin_out[b] = margin
        singular[b] = sing
    return u_tilde, s_out, u_psi_out, tt, w2, singular, margin_out


@njit(cache=True)
def outputs_kernel(x, pp):  # pragma: no cover - compiled
    batch = x.shape[0]
    out = np.empty((batch, 4, 3))
    ib = np.empty(3)
    jb = np.empty(3)
    kb = np.empty(3)
    for b in range(batch):
        s_phi = math.sin(x[b, 6])
        s_th = math.sin(x[b, 7])
        s_psi = math.sin(x[b, 8])
        c_phi = math.cos(x[b, 6])
        c_th = math.cos(x[b, 7])
        c_psi = math.cos(x[b, 8])
        ib[0] = c_th * c_psi
        ib[1] = c_th * s_psi
        ib[2] = -s_th
        jb[0] = s_th * c_psi * s_phi - s_psi * c_phi
        jb[1] = s_th * s_psi * s_phi + c_psi * c_phi
        jb[2] = c_th * s_phi
        kb[0] = s_th * c_psi * c_phi + s_psi * s_phi
        kb[1] = s_th * s_psi * c_phi - c_psi * s_phi
        kb[2] = c_th * c_phi
        wx = x[b, 9]
        wy = x[b, 10]
        p_over_m = x[b, 12] * pp[_INV_M]
        pdot_over_m = x[b, 13] * pp[_INV_M]
        for a in range(3):
            out[b, 0, a] = x[b, a]
            out[b, 1, a] = x[b, 3 + a]
            out[b, 2, a] = p_over_m * kb[a]
            out[b, 3, a] = pdot_over_m * kb[a] + p_over_m * (wy * ib[a] - wx * jb[a])
        out[b, 2, 2] -= pp[_G]
    return out


def output_derivatives_fast(x: np.ndarray, params: QuadParams) -> np.ndarray:
    """Compiled twin of :func:`vehicle_sim.dynamics.output_derivatives`, ``(B, 4, 3)``."""
    return outputs_kernel(st.check_state(x), pack_params(params))


def rk4_step_fast(
    x: np.ndarray,
    u_tilde: np.ndarray,
    params: QuadParams,
    dt_s: float,
    disturbance_accel_m_s2: np.ndarray | None = None,
    substeps: int = 1,
) -> np.ndarray:
    """Compiled twin of :func:`vehicle_sim.dynamics.rk4_step` (same arguments and result)."""
    if not (isinstance(dt_s, int | float) and np.isfinite(dt_s) and dt_s > 0.0):
        raise ParameterError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ParameterError(f"substeps must be an integer >= 1, got {substeps!r}")
    xa = np.ascontiguousarray(st.check_state(x))
    batch = xa.shape[0]
    ua = np.ascontiguousarray(st.check_batch(u_tilde, batch, (4,), "u_tilde"))
    if disturbance_accel_m_s2 is None:
        da, has = np.zeros((batch, 3)), False
    else:
        da = st.check_batch(disturbance_accel_m_s2, batch, (3,), "disturbance_accel_m_s2")
        has = True
    return rk4_kernel(xa, ua, pack_params(params), da, has, float(dt_s), substeps)


def control_fast(
    x: np.ndarray,
    ref: np.ndarray,
    fb_pos_m: np.ndarray,
    fb_vel_m_s: np.ndarray,
    params: QuadParams,
    gains: OuterLoopGains,
    yaw_gains: YawGains,
    snap_feedforward: bool = False,
    tolerance: SingularityTolerance = SingularityTolerance(),  # noqa: B008 (frozen, immutable)
) -> ControlOutput:
    """Compiled twin of :func:`vehicle_sim.controller.control` (same arguments and result)."""
    xa = st.check_state(x)
    batch = xa.shape[0]
    ra = st.check_batch(ref, batch, (5, 3), "ref")
    pa = st.check_batch(fb_pos_m, batch, (3,), "fb_pos_m")
    va = st.check_batch(fb_vel_m_s, batch, (3,), "fb_vel_m_s")
    kg = np.array([gains.k1_jerk, gains.k2_acc, gains.k3_vel, gains.k4_pos], dtype=np.float64)
    res = control_kernel(
        xa,
        ra,
        pa,
        va,
        pack_params(params),
        kg,
        float(yaw_gains.k_psi1_rate),
        float(yaw_gains.k_psi2_angle),
        bool(snap_feedforward),
        float(tolerance.min_margin),
    )
    return ControlOutput(*res)
