"""Continuum-deformation formation: α weights (eq. 2), W, L = W − I, L0 and H = −L⁻¹ L0.

Agents 0, 1, 2 (agent ids 1, 2, 3) are the leaders; every follower's desired position is the
α-weighted sum of the leaders' positions, with Σ_j α_ij = 1 and Σ_j α_ij r_{j,0} = r_{i,0}.
"""

from dataclasses import dataclass

import numpy as np

from estimator.errors import FormationError

N_LEADERS = 3
# Leaders count as collinear when the triangle's area is below this fraction of its longest
# side squared (a scale-free test of eq. (2)'s matrix being singular).
_COLLINEAR_REL_AREA = 1e-9
# α slightly below zero from round-off on a triangle edge is still "inside".
_ALPHA_TOL = 1e-12


@dataclass(frozen=True)
class Formation:
    """Reference configuration and the weight matrices of the paper's section III.

    Attributes:
        ref_xy_m: (N, 2) reference positions (x_{i,0}, y_{i,0}) in m, world frame ENU.
        n_agents: N.
        alpha: (N−3, 3) W0, row i−3 holds α_{i,1..3} of follower i (dimensionless).
        W: (N, N) weight matrix, leader rows zero, follower rows [α_i, 0].
        L: (N, N) W − I_N.
        L0: (N, 3) [I_3; 0].
        H: (N, 3) −L⁻¹ L0 = [I_3; W0]; Y_d = (I_3 ⊗ H) S_L.
    """

    ref_xy_m: np.ndarray
    n_agents: int
    alpha: np.ndarray
    W: np.ndarray
    L: np.ndarray
    L0: np.ndarray
    H: np.ndarray

    @property
    def n_followers(self) -> int:
        """N − 3."""
        return self.n_agents - N_LEADERS


def _as_ref_xy(ref_xy_m: object) -> np.ndarray:
    arr = np.asarray(ref_xy_m, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise FormationError(f"ref_xy_m must have shape (N, 2), got {arr.shape}")
    if arr.shape[0] < N_LEADERS:
        raise FormationError(f"ref_xy_m needs at least the 3 leaders, got {arr.shape[0]} rows")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0, 0])
        raise FormationError(f"ref_xy_m of agent {i + 1} is not finite: {arr[i].tolist()}")
    return arr


def _check_distinct(ref: np.ndarray) -> None:
    diff = ref[:, None, :] - ref[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    np.fill_diagonal(dist, np.inf)
    i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
    scale = max(float(np.ptp(ref, axis=0).max()), 1.0)
    if dist[i, j] <= 1e-9 * scale:
        a, b = sorted((int(i), int(j)))
        raise FormationError(
            f"agents {a + 1} and {b + 1} share the reference position {ref[a].tolist()} m; "
            "every agent needs its own point"
        )


def leader_matrix(ref_xy_m: np.ndarray) -> np.ndarray:
    """The 3×3 matrix of eq. (2): rows x_{1..3,0}, y_{1..3,0}, 1."""
    lead = ref_xy_m[:N_LEADERS]
    return np.vstack([lead[:, 0], lead[:, 1], np.ones(N_LEADERS)])


def alpha_weights(ref_xy_m: np.ndarray) -> np.ndarray:
    """α of eq. (2) for every agent, shape (N, 3); leader rows are the unit vectors.

    Raises FormationError if the leaders are collinear or coincident.
    """
    ref = _as_ref_xy(ref_xy_m)
    lead = ref[:N_LEADERS]
    e1, e2 = lead[1] - lead[0], lead[2] - lead[0]
    area2 = abs(e1[0] * e2[1] - e1[1] * e2[0])
    side = max(np.linalg.norm(e1), np.linalg.norm(e2), np.linalg.norm(lead[2] - lead[1]))
    if side == 0.0 or area2 <= _COLLINEAR_REL_AREA * side * side:
        raise FormationError(
            "leaders 1, 2, 3 are collinear or coincident "
            f"(reference positions {lead.tolist()} m, triangle area {area2 / 2:.3g} m²): "
            "eq. (2) is singular; place them at the vertices of a proper triangle"
        )
    rhs = np.vstack([ref[:, 0], ref[:, 1], np.ones(ref.shape[0])])
    return np.linalg.solve(leader_matrix(ref), rhs).T


def build_formation(ref_xy_m: object, *, allow_negative_alpha: bool = False) -> Formation:
    """Build the formation of N agents from their reference positions (m).

    Args:
        ref_xy_m: (N, 2) reference positions, agents 0..2 the leaders.
        allow_negative_alpha: the paper requires positive weights (followers inside the
            leaders' triangle); set True to accept followers outside it.

    Raises:
        FormationError: wrong shape, non-finite or shared positions, collinear leaders, or a
            follower outside the leaders' triangle (unless allowed).
    """
    ref = _as_ref_xy(ref_xy_m)
    alpha_all = alpha_weights(ref)  # first, so singular leaders get their own message
    _check_distinct(ref)
    n = ref.shape[0]
    w0 = alpha_all[N_LEADERS:]
    if not allow_negative_alpha:
        for row, a in enumerate(w0):
            if np.any(a < -_ALPHA_TOL):
                agent = row + N_LEADERS + 1
                raise FormationError(
                    f"follower {agent} at {ref[row + N_LEADERS].tolist()} m lies outside the "
                    f"leaders' triangle: α = {np.round(a, 6).tolist()} has a negative weight; "
                    "move it strictly inside the triangle"
                )
    w = np.zeros((n, n))
    w[N_LEADERS:, :N_LEADERS] = w0
    lap = w - np.eye(n)
    l0 = np.zeros((n, N_LEADERS))
    l0[:N_LEADERS] = np.eye(N_LEADERS)
    # Solve rather than invert; L is unit lower block-triangular, so this is exact to round-off.
    h = -np.linalg.solve(lap, l0)
    for arr in (ref, w0, w, lap, l0, h):
        arr.setflags(write=False)
    return Formation(ref_xy_m=ref, n_agents=n, alpha=w0, W=w, L=lap, L0=l0, H=h)


def desired_positions(formation: Formation, lead: np.ndarray) -> np.ndarray:
    """Every agent's desired orders from the leaders', via Y_d = (I_3 ⊗ H) S_L.

    Args:
        formation: the formation.
        lead: (3, K, 3) leader orders ``lead[axis, order, leader]`` (m, m/s, …), K ≥ 1
            (K = 5 for position … snap).

    Returns:
        (3, K, N) ``desired[axis, order, agent]``; leader columns equal ``lead``.
    """
    arr = np.asarray(lead, dtype=float)
    if arr.ndim != 3 or arr.shape[0] != 3 or arr.shape[2] != N_LEADERS or arr.shape[1] < 1:
        raise FormationError(f"lead must have shape (3, K, 3), got {arr.shape}")
    return np.einsum("nl,akl->akn", formation.H, arr)
