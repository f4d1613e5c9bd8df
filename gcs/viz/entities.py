"""Entity paths and timelines of an mqs Rerun recording, in one place.

Agents appear by agent id (index + 1, docs/conventions.md) in entity names and labels.
"""

from __future__ import annotations

#: timelines: `step` counts fusion-center steps k; `sim_time` is t_k = k·Δt as a duration
STEP = "step"
SIM_TIME = "sim_time"

WORLD = "world"
OBSTACLES_BOXES = "world/obstacles/boxes"
OBSTACLES_CYLINDERS = "world/obstacles/cylinders"
WAYPOINTS = "world/plan/waypoints"
LEADER_PATHS = "world/plan/leader_paths"
LEADER_TRIANGLE = "world/formation/leader_triangle"
AGENTS_TRUE = "world/agents/true"
AGENTS_ESTIMATE = "world/agents/estimate"
AGENTS_COVARIANCE = "world/agents/estimate_covariance"
TRAILS = "world/trails"
SENSING_GRAPH = "world/sensing_graph"

PLOTS = "plots"
TRACKING = "plots/tracking_error_m"
ESTIMATION = "plots/estimation_error_m"
ROTORS = "plots/rotor_speed_rad_s"
ATTITUDE = "plots/attitude_deg"
CERTIFICATE = "plots/certificate_m"

DELTA = f"{TRACKING}/delta"
OMEGA_MAX = f"{ROTORS}/omega_max"
CERTIFICATE_VALUE = f"{CERTIFICATE}/sigma_min_Q_times_d_min"
CERTIFICATE_LIMIT = f"{CERTIFICATE}/limit_2_delta_plus_eps"
MIN_SEPARATION = f"{CERTIFICATE}/min_separation"


def agent_entity(group: str, index: int) -> str:
    """Entity of agent `index` (0-based) under a plot group: `<group>/agent_<id>`."""
    return f"{group}/agent_{index + 1}"


def per_agent_plot_entities(n_agents: int) -> list[str]:
    """Every per-agent time-series entity of a recording with `n_agents` agents."""
    groups = (TRACKING, ESTIMATION, ROTORS, ATTITUDE)
    return [agent_entity(g, i) for g in groups for i in range(n_agents)]
