"""The colours every view of a run shares (Rerun, Foxglove, figures): RGB(A) 0..255.

Leaders red and followers blue, as in the paper's Fig. 1a; the estimate orange; limits green.
Kept free of viewer imports, so that the log writer can colour its Foxglove scene with them.
"""

from __future__ import annotations

import numpy as np

from estimator.formation import N_LEADERS

LEADER_RGB = (214, 39, 40)
FOLLOWER_RGB = (31, 119, 180)
ESTIMATE_RGB = (255, 160, 40)
LIMIT_RGB = (40, 160, 60)
OBSTACLE_RGBA = (120, 120, 120, 140)
GRAPH_RGB = (60, 110, 220)
#: per-agent line colours (matplotlib's tab10, cycled)
AGENT_PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
ROTOR_SHADES = (1.0, 0.8, 0.6, 0.4)


def agent_rgb(index: int) -> tuple[int, int, int]:
    return AGENT_PALETTE[index % len(AGENT_PALETTE)]


def role_colors(n_agents: int) -> np.ndarray:
    """(N, 3) uint8: leaders red, followers blue (as in the paper's Fig. 1a)."""
    out = np.tile(np.array(FOLLOWER_RGB, dtype=np.uint8), (n_agents, 1))
    out[:N_LEADERS] = LEADER_RGB
    return out
