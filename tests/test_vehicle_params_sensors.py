"""Parameters (validation, overrides) and sensor models (values, noise, RNG draw order)."""

import dataclasses

import numpy as np
import pytest

from vehicle_sim import state as st
from vehicle_sim.errors import ParameterError, SensorConfigError, ShapeError
from vehicle_sim.params import QuadParams
from vehicle_sim.sensors import draw_disturbance, measure_absolute, measure_relative


def test_table_one_defaults_and_derived_constants():
    p = QuadParams()
    assert (p.mass_kg, p.gravity_m_s2, p.arm_length_m) == (0.468, 9.81, 0.225)
    assert (p.ixx_kg_m2, p.iyy_kg_m2, p.izz_kg_m2) == (4.856e-3, 4.856e-3, 8.801e-3)
    assert (p.thrust_coeff_n_s2, p.torque_coeff_n_m_s2) == (2.98e-6, 1.14e-7)
    assert p.inv_izz_1_kg_m2 * p.izz_kg_m2 == pytest.approx(1.0)
    # 4 b ω_hover² = m g.
    assert 4 * p.thrust_coeff_n_s2 * p.hover_rotor_speed_rad_s**2 == pytest.approx(0.468 * 9.81)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mass_kg = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        p.mixer[0, 0] = 1.0


def test_overrides_and_validation():
    heavy = QuadParams.from_mapping({"mass_kg": 1.0})
    assert heavy.hover_thrust_n == pytest.approx(9.81) and heavy == QuadParams(mass_kg=1.0)
    with pytest.raises(ParameterError, match="mass_kg"):
        QuadParams(mass_kg=0.0)
    with pytest.raises(ParameterError, match="izz_kg_m2"):
        QuadParams(izz_kg_m2=float("nan"))
    with pytest.raises(ParameterError, match=r"unknown quadcopter parameter\(s\) \['mas'\]"):
        QuadParams.from_mapping({"mas": 1.0})
    with pytest.raises(ShapeError, match="pos_m"):
        st.hover_state(np.zeros(3), QuadParams())


def own_and_neighbours():
    rng = np.random.default_rng(0)
    return rng.normal(size=(4, 3)), rng.normal(size=(3, 4, 3))


def test_noise_free_measurements_are_the_truth():
    own, nb = own_and_neighbours()
    rng = np.random.default_rng(1)
    np.testing.assert_array_equal(measure_absolute(own, (0, 2), 0.0, rng)[:, 0], own[[0, 2]])
    rel = measure_relative(own, nb, (0, 1, 2, 3), 0.0, rng)
    assert rel.shape == (4, 3, 3)
    for k in range(4):
        for j in range(3):
            np.testing.assert_array_equal(rel[k, j], nb[j, k] - own[k])


def test_noise_follows_the_conventions_draw_order():
    """Noise = σ · standard_normal((len(orders), rows, 3)), then σ_d · standard_normal(3)."""
    own, nb = own_and_neighbours()
    seed = np.random.SeedSequence(42).spawn(2)[1]
    rng, twin = np.random.default_rng(seed), np.random.default_rng(seed)
    y = measure_relative(own, nb, (0, 1), 0.1, rng)
    d = draw_disturbance(0.2, rng)
    noise = twin.standard_normal((2, 3, 3))
    np.testing.assert_array_equal(
        y, (nb[:, [0, 1]].transpose(1, 0, 2) - own[[0, 1]][:, None]) + 0.1 * noise
    )
    np.testing.assert_array_equal(d, 0.2 * twin.standard_normal(3))


def test_noise_statistics():
    own, _ = own_and_neighbours()
    rng = np.random.default_rng(3)
    samples = np.stack([measure_absolute(own, (0,), 0.1, rng)[0, 0] for _ in range(4000)])
    err = samples - own[0]
    assert np.abs(err.mean(axis=0)).max() < 4 * 0.1 / np.sqrt(4000)
    np.testing.assert_allclose(err.std(axis=0), 0.1, rtol=0.05)


def test_bad_sensor_settings():
    own, nb = own_and_neighbours()
    rng = np.random.default_rng(0)
    for orders in [(), (1, 0), (0, 0), (0, 4), (-1,)]:
        with pytest.raises(SensorConfigError, match="orders"):
            measure_absolute(own, orders, 0.1, rng)
    with pytest.raises(SensorConfigError, match="sigma"):
        measure_absolute(own, (0,), -0.1, rng)
    with pytest.raises(SensorConfigError, match="sigma_m_s2"):
        draw_disturbance(float("inf"), rng)
    with pytest.raises(ShapeError, match="neighbours"):
        measure_relative(own, nb[:, :3], (0,), 0.1, rng)
    with pytest.raises(ShapeError, match="own"):
        measure_relative(own[:3], nb, (0,), 0.1, rng)


def test_coefficients_too_small_to_invert_are_refused_by_name():
    # found by the scenario fuzzer: b = 5e-324 passed "> 0", then b·l underflowed to 0
    with pytest.raises(ParameterError, match="thrust_coeff_n_s2 = 5e-324"):
        QuadParams(thrust_coeff_n_s2=5e-324)
