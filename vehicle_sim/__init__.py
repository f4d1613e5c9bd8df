"""One simulated quadcopter (or a batch): parameters, dynamics, controller, rotors, sensors.

Modules (numpy reference first, compiled twins last):

- ``params``: :class:`QuadParams`, the paper's Table I with derived constants (mixer, hover).
- ``state``: the ``(B, 14)`` state layout (``POS``, ``VEL``, ``EULER``, ``RATES``, ``THRUST``,
  ``THRUST_RATE``) and ``hover_state``.
- ``attitude``: 3-2-1 Euler kinematics (R, Γ⁻¹, B̃2), elementwise.
- ``dynamics``: ``state_derivative``, ``rk4_step``, ``output_derivatives``.
- ``controller``: feedback-linearising ``control`` -> ``ControlOutput``; ``YawGains``.
- ``rotors``: rotor speeds from u = (p, τ), ``RotorViolation``, ``find_violations``.
- ``sensors``: per-vehicle ``measure_absolute``, ``measure_relative``, ``draw_disturbance``.
- ``swarm_sensing``: ``SensingPlan`` and ``sense_swarm`` (all vehicles, same draws).
- ``numba_backend`` / ``numba_sensing``: compiled twins (``control_fast``, ``rk4_step_fast``,
  ``output_derivatives_fast``, ``SwarmSensorFast``); importing them imports numba.

Every batched function uses elementwise arithmetic only, so row i of a batch equals the same
vehicle computed alone, bit for bit: a vehicle process (batch 1) and the in-process engine
(batch N) produce the same numbers.
"""
