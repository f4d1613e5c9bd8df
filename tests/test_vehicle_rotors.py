"""Mixer round trip and the rotor-speed safety condition 0 < ω ≤ ω_max."""

import numpy as np
import pytest

from estimator.gains import OuterLoopGains
from vehicle_sim import state as st
from vehicle_sim.controller import YawGains, control
from vehicle_sim.errors import ParameterError, ShapeError
from vehicle_sim.params import QuadParams
from vehicle_sim.rotors import RotorViolation, find_violations, rotor_speed_sq_from_u, rotor_speeds

PARAMS = QuadParams()
GAINS = OuterLoopGains()
YAW = YawGains()


def test_mixer_inverse_round_trips_and_matches_the_paper():
    b, bl, k = 2.98e-6, 2.98e-6 * 0.225, 1.14e-7
    paper = np.array([[b, b, b, b], [0, -bl, 0, bl], [-bl, 0, bl, 0], [-k, k, -k, k]])
    np.testing.assert_array_equal(PARAMS.mixer, paper)
    np.testing.assert_allclose(PARAMS.mixer @ PARAMS.mixer_inv, np.eye(4), atol=1e-12)
    w2 = np.random.default_rng(2).uniform(1e5, 5e5, (50, 4))
    u = w2 @ PARAMS.mixer.T
    np.testing.assert_allclose(rotor_speed_sq_from_u(u, PARAMS), w2, rtol=1e-10)


def test_rotor_speeds_never_nan():
    w = rotor_speeds(np.array([[4.0, 0.0, -1.0, 9.0]]))
    np.testing.assert_array_equal(w, [[2.0, 0.0, 0.0, 3.0]])


def hover_command(batch: int = 2):
    x = st.hover_state(np.zeros((batch, 3)), PARAMS)
    return x, control(x, np.zeros((batch, 5, 3)), x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)


def test_hover_is_safe_at_the_paper_limit():
    _, out = hover_command()
    assert find_violations(out.rotor_speed_sq, [1, 2], 0.0, 750.0) == []


def test_too_low_omega_max_is_reported_per_rotor():
    _, out = hover_command()
    found = find_violations(out.rotor_speed_sq, [4, 7], 1.25, 600.0, out.singular)
    assert [(v.agent_id, v.rotor, v.kind) for v in found] == [
        (a, r, "over_max") for a in (4, 7) for r in (1, 2, 3, 4)
    ]
    assert all(v.t_s == 1.25 for v in found)
    assert all(v.value == pytest.approx(PARAMS.hover_rotor_speed_rad_s) for v in found)
    assert "agent 4 rotor 1" in found[0].describe()


def test_extreme_manoeuvre_is_reported():
    # Demand a 100 m sideways jump at once: huge torques, some rotors would need ω² < 0.
    x, _ = hover_command(1)
    ref = np.zeros((1, 5, 3))
    ref[0, 0] = [100.0, 0.0, 0.0]
    out = control(x, ref, x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)
    found = find_violations(out.rotor_speed_sq, [2], 3.0, 750.0, out.singular)
    kinds = {v.kind for v in found}
    assert "nonpositive" in kinds and "over_max" in kinds
    for v in found:
        w2 = out.rotor_speed_sq[0, v.rotor - 1]
        if v.kind == "nonpositive":
            assert v.value == w2 <= 0.0
        else:
            assert v.value == pytest.approx(np.sqrt(w2)) and v.value > 750.0


def test_singular_controller_is_reported_once():
    x, _ = hover_command(2)
    x[1, st.THETA] = np.pi / 2
    out = control(x, np.zeros((2, 5, 3)), x[:, st.POS], x[:, st.VEL], PARAMS, GAINS, YAW)
    found = find_violations(
        out.rotor_speed_sq, [1, 5], 0.5, 750.0, out.singular, out.singular_margin
    )
    assert found == [RotorViolation(5, 0, 0.5, float(out.singular_margin[1]), "singular")]


def test_bad_arguments():
    _, out = hover_command()
    with pytest.raises(ShapeError, match="agent_ids"):
        find_violations(out.rotor_speed_sq, [1], 0.0, 750.0)
    with pytest.raises(ParameterError, match="omega_max_rad_s"):
        find_violations(out.rotor_speed_sq, [1, 2], 0.0, -1.0)
    with pytest.raises(ShapeError, match="thrust_torque"):
        rotor_speed_sq_from_u(np.zeros(4), PARAMS)
