"""The three forms of the fusion-center filter, sharing one ``step`` interface.

- :class:`AxisFilter` (default): the model splits exactly by axis and Q, R, the mask and the
  gains are the same for every axis, so one 4N×4N covariance recursion serves all three axes,
  whose states are updated together as the columns of a (3, 4N) array. The update uses the
  information form P⁺ = (P⁻⁻¹ + Cᵀ C / r)⁻¹ because C has ~3× more rows than the state, so
  two 4N Cholesky inversions beat one (len(orders)·m0)-sized solve; P⁻ ≥ Q keeps it well
  conditioned. Joseph's form, when asked, goes through the explicit gain instead.
- :class:`FullFilter`: the paper's 12N recursion written literally with A_SYS, B_SYS, C_SYS.
- :class:`SteadyStateFilter`: the converged posterior covariance P⁺∞ from the Riccati
  equation, so the gain is fixed: K = P⁺∞ Cᵀ / r.
"""

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
from numba import njit
from scipy.linalg import lapack

from estimator.errors import FilterError
from estimator.kalman import FilterSettings, predict, update
from estimator.layout import full_to_state, lead_to_full, measurements_to_full
from estimator.network import N_ORDERS, NetworkModel, discretise, discretise_matrices
from estimator.riccati import SteadyStateCache

# Sparse F and C pay off once the state is a few hundred long.
_SPARSE_MIN_AGENTS = 40
# Above this, the steady form applies P⁺∞ and sparse Cᵀ instead of a dense n×m gain.
_STEADY_DENSE_MAX_AGENTS = 96
DEFAULT_STEADY_CACHE = SteadyStateCache()


def _as_float(a: object) -> np.ndarray:
    if type(a) is np.ndarray and a.dtype == np.float64:
        return a
    return np.asarray(a, dtype=float)


def _forgotten(p: np.ndarray, idx: np.ndarray, var: float) -> np.ndarray:
    """A copy of covariance p with the rows and columns idx set to var·I."""
    out = p.copy()
    out[idx, :] = 0.0
    out[:, idx] = 0.0
    out[idx, idx] = var
    return out


def _spd_inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix by Cholesky (LAPACK potrf/potri)."""
    c, info = lapack.dpotrf(a, lower=0, clean=1)
    if info != 0:
        raise FilterError(f"covariance lost positive definiteness (potrf info={info})")
    inv, info = lapack.dpotri(c, lower=0)
    if info != 0:
        raise FilterError(f"covariance inversion failed (potri info={info})")
    # potri fills the upper triangle; clean=1 left the lower one zero.
    return inv + np.triu(inv, 1).T


class BaseFilter:
    """Shared input checking, state layout and inspection.

    Attributes after each ``step``: ``x`` (3, 4, N) posterior, ``p_diag`` (3, 4, N)
    posterior variances, ``x_prior`` (3, 4, N), ``innovation`` (3, len(orders), m0) with NaN
    in rows that did not arrive, ``gain`` (the last update's gain over the rows used), ``k``
    (steps taken).
    """

    def __init__(
        self, model: NetworkModel, dt_s: float, settings: FilterSettings, x0: np.ndarray
    ) -> None:
        if not isinstance(model, NetworkModel):
            raise FilterError(f"model must be a NetworkModel, got {type(model).__name__}")
        self.model = model
        self.settings = settings
        self.discrete = discretise(model, dt_s, settings.discretisation)
        self.n_agents = model.n_agents
        self.m0 = model.graph.n_rows
        self.n_orders = len(model.orders)
        self.n_states = N_ORDERS * self.n_agents
        self._q_var = float(settings.process_sigma) ** 2
        self._r_var = float(settings.measurement_sigma) ** 2
        x0_arr = np.asarray(x0, dtype=float)
        if x0_arr.shape != (3, N_ORDERS, self.n_agents):
            raise FilterError(f"x0 must have shape (3, 4, {self.n_agents}), got {x0_arr.shape}")
        if not np.all(np.isfinite(x0_arr)):
            raise FilterError("x0 has non-finite entries")
        self._x0 = x0_arr
        self._all_rows_mask = np.ones(self.m0, dtype=bool)
        self._row_cache: dict[bytes, np.ndarray] = {}
        self.k = 0

    # ----- input checking -------------------------------------------------------------
    def _check_step(
        self, lead_prev: np.ndarray | None, y: np.ndarray, mask: np.ndarray | None
    ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        """Shapes and mask; finiteness is checked on the result (see ``_check_finite``)."""
        ut = None
        if lead_prev is not None:
            lead = _as_float(lead_prev)
            if lead.ndim != 3 or lead.shape[0] != 3 or lead.shape[2] != 3 or lead.shape[1] < 4:
                raise FilterError(
                    f"lead_prev must have shape (3, 5, 3) or (3, 4, 3), got {lead.shape}"
                )
            ut = lead[:, :N_ORDERS, :].reshape(3, 4 * 3)
        y_arr = _as_float(y)
        if y_arr.shape != (3, self.n_orders, self.m0):
            raise FilterError(
                f"y must have shape (3, {self.n_orders}, {self.m0}) (axis, measured order, C0 "
                f"row), got {y_arr.shape}"
            )
        mask_arr = None
        if mask is not None:
            mask_arr = np.asarray(mask)
            if mask_arr.shape != (self.m0,) or mask_arr.dtype != bool:
                raise FilterError(
                    f"mask must be a bool array of shape ({self.m0},), got "
                    f"{mask_arr.dtype} {mask_arr.shape}"
                )
            if mask_arr.all():
                mask_arr = None
        return ut, y_arr.reshape(3, self.n_orders * self.m0), mask_arr

    def _check_finite(
        self,
        new_state: np.ndarray,
        ut: np.ndarray | None,
        yt: np.ndarray,
        mask: np.ndarray | None,
    ) -> None:
        """Raise, naming the culprit, if a non-finite input reached the estimate.

        A NaN or inf in the leader input or in a row that arrived always propagates into the
        posterior (NaN·0 is NaN), so one check of the result replaces checks of every input
        on the fast path; the filter's state is left as it was before the step.
        """
        if np.isfinite(new_state).all():
            return
        if ut is not None and not np.isfinite(ut).all():
            raise FilterError("lead_prev has non-finite entries")
        y3 = yt.reshape(3, self.n_orders, self.m0)
        arrived = y3 if mask is None else np.where(mask, y3, 0.0)
        bad = np.argwhere(~np.isfinite(arrived))
        if bad.size:
            a, o, r = bad[0]
            raise FilterError(
                f"y has a non-finite value in a row that arrived (axis {a}, order index {o}, "
                f"C0 row {r}); mark missing rows False in mask"
            )
        raise FilterError("the estimate became non-finite (covariance or state overflow)")

    # ----- going back: filtering a late measurement at its own step ----------------------
    def checkpoint(self) -> dict[str, Any]:
        """The filter's whole state now, to :meth:`restore` later (`gcs.fusion` keeps one per
        step of its history and re-runs from a late measurement's step). A step never writes
        into the arrays it keeps: it replaces them, so a shallow copy of the attributes is a
        snapshot (the caches in it are pure functions of the model and may be shared)."""
        return dict(self.__dict__)

    def restore(self, checkpoint: dict[str, Any]) -> None:
        """Go back to the state :meth:`checkpoint` took; the next ``step`` continues from it."""
        self.__dict__.clear()
        self.__dict__.update(checkpoint)

    # ----- the swarm changes: a lost vehicle, a rejoining one -------------------------------
    def remodel(self, model: NetworkModel) -> "BaseFilter":
        """The same filter over a re-formed measurement model (in-neighbours re-selected, same
        agents and orders): the estimate and, where the form keeps one, its covariance are
        carried over; the caches of the old rows are not."""
        if model.n_agents != self.n_agents or model.orders != self.model.orders:
            raise FilterError(
                f"remodel needs the same agents and orders: {model.n_agents} agents, orders "
                f"{model.orders}; this filter has {self.n_agents}, {self.model.orders}"
            )
        new = type(self)(model, self.discrete.dt_s, self.settings, self.x)
        new.k = self.k
        new._carry_covariance(self)
        return new

    def _carry_covariance(self, old: "BaseFilter") -> None:
        """Take over ``old``'s covariance (a form whose covariance follows from C keeps its own)."""

    def _state_index(self, agent: int) -> np.ndarray:
        """Indices of agent ``agent``'s four orders in one axis's state vector (order-major)."""
        return np.arange(N_ORDERS) * self.n_agents + agent

    def forget_agent(self, agent: int, sigma: float) -> None:
        """Forget what the filter knew of agent ``agent`` (0-based): its covariance becomes
        σ² I, uncorrelated with the rest, so that the next measurements of it decide its
        estimate (a vehicle that rejoins after being lost starts afresh, not from its stale
        estimate). The steady form's gain is fixed: it keeps its covariance, and its estimate
        of the agent converges at that gain's rate."""
        if not (np.isfinite(sigma) and sigma > 0):
            raise FilterError(f"sigma must be finite and > 0, got {sigma!r}")
        self._forget(agent, float(sigma) ** 2)

    def _forget(self, agent: int, var: float) -> None:
        """The covariance rows and columns of one agent's states set to var·I."""

    # ----- a compiled caller taking steps itself (gcs.compiled_loop) ----------------------
    def fixed_gain_state(self) -> tuple[np.ndarray, np.ndarray] | None:
        """([Φᵀ; Γᵀ; Kᵀ] (4N + 12 + rows, 4N), posterior (3, 4N)) when the next steps with
        every row arrived are the fixed-gain product `stacked_posterior` (dense path), else
        None. A caller that takes such steps itself reports them with
        :meth:`commit_fixed_steps`."""
        return None

    def commit_fixed_steps(
        self, n_steps: int, xt_prev: np.ndarray, ut: np.ndarray, yt: np.ndarray, xt: np.ndarray
    ) -> None:
        """Adopt `n_steps` fixed-gain steps taken outside: the last one went from posterior
        xt_prev (3, 4N) with input ut (3, 12) and measurements yt (3, rows) to xt."""
        raise FilterError(f"{type(self).__name__} has no fixed gain to take steps with")

    def _axis_rows(self, mask: np.ndarray | None) -> np.ndarray:
        """Indices into the per-axis output (order block, C0 row) of the rows that arrived."""
        key = b"all" if mask is None else mask.tobytes()
        rows = self._row_cache.get(key)
        if rows is None:
            m = self._all_rows_mask if mask is None else mask
            idx = np.flatnonzero(m)
            rows = np.concatenate([k * self.m0 + idx for k in range(self.n_orders)])
            self._row_cache[key] = rows
        return rows

    def _rows_to_layout(self, values_t: np.ndarray, rows: np.ndarray) -> np.ndarray:
        out = np.full((3, self.n_orders * self.m0), np.nan)
        out[:, rows] = values_t
        return out.reshape(3, self.n_orders, self.m0)


@njit(cache=True)
def stacked_posterior(xt, ut, yt, stacked):  # pragma: no cover - compiled
    """x⁺ = [x u y] · [Φᵀ; Γᵀ; Kᵀ] for the three axes: xt (3, 4N), ut (3, 12), yt (3, rows),
    stacked (4N + 12 + rows, 4N). Summed row by row in one fixed order, so a frozen step and the
    engine's compiled loop (`gcs.compiled_loop`), which both call this, agree bit for bit; at
    N = 8 it is ~2× faster than numpy's concatenate and matmul, whose cost is call overhead."""
    n_x, n_u = xt.shape[1], ut.shape[1]
    out = np.zeros((3, stacked.shape[1]))
    for a in range(3):
        _accumulate(out[a], xt[a], stacked, 0)
        _accumulate(out[a], ut[a], stacked, n_x)
        _accumulate(out[a], yt[a], stacked, n_x + n_u)
    return out


@njit(cache=True, inline="always")
def _accumulate(out, v, stacked, base):  # pragma: no cover - compiled
    for i in range(v.size):
        vi = v[i]
        row = stacked[base + i]
        for j in range(out.size):
            out[j] += vi * row[j]


class FixedGain:
    """The update x⁺ = x⁻ + K (y − C x⁻) with a fixed K = P⁺ Cᵀ / r over the rows of ``c``.

    Shared by the steady-state filter (P⁺ = P⁺∞) and the per-axis filter once its covariance
    has converged (P⁺ frozen). Dense: x⁺ = Φ x + Γ u + K y with Φ = (I − KC) F and
    Γ = (I − KC) G in one pass. Sparse (large N): F, G and C stay sparse and K ν is applied as
    P⁺ (Cᵀ ν) / r, so no dense 4N × rows gain is formed.
    """

    def __init__(
        self,
        f: np.ndarray,
        g: np.ndarray,
        c: np.ndarray,
        p_post: np.ndarray,
        r_var: float,
        *,
        dense: bool,
        gain_dtype: str = "float64",
    ) -> None:
        self.dense = dense
        self._ft = np.ascontiguousarray(f.T)
        self._gt = np.ascontiguousarray(g.T)
        if dense:
            k_gain = (p_post @ c.T) / r_var
            ikc = np.eye(f.shape[0]) - k_gain @ c
            self._phi_t = np.ascontiguousarray((ikc @ f).T)
            self._gam_t = np.ascontiguousarray((ikc @ g).T)
            self._k_t = np.ascontiguousarray(k_gain.T)
            self._ct = np.ascontiguousarray(c.T)
            # [Φᵀ; Γᵀ; Kᵀ]: one product of [x u y] a step (fewer calls at small N)
            self._stacked = np.vstack([self._phi_t, self._gam_t, self._k_t])
        else:
            self._f = scipy.sparse.csr_array(f)
            self._g = scipy.sparse.csr_array(g)
            self._c = scipy.sparse.csr_array(c)
            # float32 halves the memory traffic of the dominant dense product (large N);
            # the estimate then agrees with float64 to ~1e-6 relative, not to round-off.
            self._gain_dtype = np.dtype(gain_dtype)
            self._p_scaled = np.ascontiguousarray(p_post / r_var, dtype=gain_dtype)

    def prior(self, xt: np.ndarray, ut: np.ndarray | None) -> np.ndarray:
        """x⁻ = F x + G u per axis (rows of the (3, 4N) array); x itself when ut is None."""
        if ut is None:
            return xt
        if self.dense:
            return xt @ self._ft + ut @ self._gt
        return (self._f @ xt.T).T + (self._g @ ut.T).T

    def update(
        self,
        xt: np.ndarray,
        ut: np.ndarray | None,
        yt: np.ndarray,
        rows: np.ndarray | None = None,
    ) -> np.ndarray:
        """The posterior (3, 4N) from the last posterior xt, the input ut and the measurements
        yt (3, rows of c), or, with ``rows``, only those rows of c (the columns of K for them)
        with yt (3, len(rows))."""
        if rows is None and self.dense and ut is not None:
            return stacked_posterior(xt, ut, yt, self._stacked)
        xp = self.prior(xt, ut)
        if self.dense:
            ct, kt = (self._ct, self._k_t) if rows is None else (self._ct[:, rows], self._k_t[rows])
            return xp + (yt - xp @ ct) @ kt
        cu = self._c if rows is None else self._c[rows]
        nu = yt - (cu @ xp.T).T
        corr = (cu.T @ nu.T).T.astype(self._gain_dtype, copy=False)
        return xp + corr @ self._p_scaled


@dataclass(frozen=True)
class _Frozen:
    """A converged covariance for one set of arrived rows, and its fixed-gain update."""

    key: bytes
    rows: np.ndarray
    p_prior: np.ndarray
    p_post: np.ndarray
    p_diag: np.ndarray  # (3, 4, N), read-only
    fixed: FixedGain


class AxisFilter(BaseFilter):
    """Per-axis time-varying Kalman filter with one shared covariance (the default form)."""

    def __init__(
        self,
        model: NetworkModel,
        dt_s: float,
        settings: FilterSettings,
        x0: np.ndarray,
        *,
        sparse: bool | None = None,
    ) -> None:
        super().__init__(model, dt_s, settings, x0)
        self.sparse = self.n_agents >= _SPARSE_MIN_AGENTS if sparse is None else bool(sparse)
        f, g, c = self.discrete.f_axis, self.discrete.g_axis, model.c_axis
        if self.sparse:
            self._f = scipy.sparse.csr_array(f)
            self._g = scipy.sparse.csr_array(g)
            self._c = scipy.sparse.csr_array(c)
        else:
            self._f, self._g, self._c = np.array(f), np.array(g), np.array(c)
        self._ft = np.ascontiguousarray(f.T)
        self._gt = np.ascontiguousarray(g.T)
        self._info_cache: dict[bytes, tuple[object, np.ndarray]] = {}
        self._xt = self._x0.reshape(3, self.n_states).copy()
        self.p_post = (settings.initial_sigma**2) * np.eye(self.n_states)
        self.p_prior = self.p_post.copy()
        self._xt_prior = self._xt.copy()
        self._nu = np.zeros((3, 0))
        self._rows = np.zeros(0, dtype=int)
        self._k_gain: np.ndarray | None = None
        # The converged covariance for one set of arrived rows (see FilterSettings.freeze_rtol)
        self._frozen: _Frozen | None = None
        self._last_key: bytes | None = None
        # after a frozen step: (last posterior, input, measurements used) for x_prior/innovation
        self._lazy: tuple[np.ndarray, np.ndarray | None, np.ndarray] | None = None

    def _measurement(self, mask: np.ndarray | None) -> tuple[object, np.ndarray]:
        """(C rows that arrived, Cᵀ C / r for them), cached per mask."""
        key = b"all" if mask is None else mask.tobytes()
        hit = self._info_cache.get(key)
        if hit is None:
            rows = self._axis_rows(mask)
            cu = self._c[rows]
            j = (cu.T @ cu) / self._r_var
            j = j.toarray() if scipy.sparse.issparse(j) else np.asarray(j)
            hit = (cu, j)
            self._info_cache[key] = hit
        return hit

    def step(
        self, lead_prev: np.ndarray | None, y: np.ndarray, mask: np.ndarray | None = None
    ) -> np.ndarray:
        """Predict with the previous step's leader input (skip if None), update with ``y``.

        Args:
            lead_prev: (3, 5, 3) leader orders of step k−1, or None at k = 0.
            y: (3, len(orders), m0) measurements of step k.
            mask: (m0,) bool, the C0 rows that arrived (None: all).

        Returns:
            The posterior estimate (3, 4, N).
        """
        ut, yt, mask = self._check_step(lead_prev, y, mask)
        key = b"all" if mask is None else mask.tobytes()
        frozen = self._frozen
        if frozen is not None and ut is not None and frozen.key == key:
            return self._frozen_step(frozen, ut, yt, mask)
        self._frozen = self._lazy = None
        if ut is not None:
            if self.sparse:
                xp = (self._f @ self._xt.T).T + ut @ self._gt
                fp = self._f @ self.p_post
                pp = (self._f @ fp.T).T
            else:
                xp = self._xt @ self._ft + ut @ self._gt
                pp = self._f @ self.p_post @ self._ft
            pp = 0.5 * (pp + pp.T)
            pp[np.diag_indices_from(pp)] += self._q_var
        else:
            xp, pp = self._xt, self.p_post
        rows = self._axis_rows(mask)
        cu, j = self._measurement(mask)
        nu = yt[:, rows] - (cu @ xp.T).T
        if rows.size == 0:
            post, xt, k_gain = pp, xp, np.zeros((self.n_states, 0))
        elif self.settings.joseph:
            cu_d = cu.toarray() if scipy.sparse.issparse(cu) else cu
            s = cu_d @ pp @ cu_d.T
            s[np.diag_indices_from(s)] += self._r_var
            k_gain = np.linalg.solve(s, cu_d @ pp).T  # K = P⁻ Cᵀ S⁻¹ (S symmetric)
            ikc = np.eye(self.n_states) - k_gain @ cu_d
            # Joseph: stays symmetric positive definite even with a rounded gain.
            post = ikc @ pp @ ikc.T + self._r_var * (k_gain @ k_gain.T)
            post = 0.5 * (post + post.T)
            xt = xp + nu @ k_gain.T
        else:
            post = _spd_inverse(_spd_inverse(pp) + j)
            corr = (cu.T @ nu.T).T
            xt = xp + (corr @ post) / self._r_var  # K ν = P⁺ Cᵀ ν / r
            k_gain = None
        self._check_finite(xt, ut, yt, mask)
        if ut is not None and key == self._last_key:
            self._frozen = self._freeze(key, rows, cu, pp, post)
        if self._frozen is not None:
            pp, post = self._frozen.p_prior, self._frozen.p_post
        self._last_key = key
        self._xt_prior, self.p_prior, self.p_post, self._xt = xp, pp, post, xt
        self._nu, self._rows, self._k_gain, self._cu = nu, rows, k_gain, cu
        self.k += 1
        return self.x

    def _frozen_step(
        self, frozen: _Frozen, ut: np.ndarray, yt: np.ndarray, mask: np.ndarray | None
    ) -> np.ndarray:
        """One step with the covariance held at its converged value: the state update only."""
        y_used = yt if mask is None else yt[:, frozen.rows]
        xt = frozen.fixed.update(self._xt, ut, y_used)
        self._check_finite(xt, ut, yt, mask)
        self._lazy = (self._xt, ut, y_used)
        self._xt = xt
        self.k += 1
        return self.x

    def _freeze(
        self, key: bytes, rows: np.ndarray, cu: object, pp: np.ndarray, post: np.ndarray
    ) -> _Frozen | None:
        """The frozen covariance if this step, with the same rows as the last, moved P⁻ and
        P⁺ by at most freeze_rtol of their largest entry."""
        rtol = self.settings.freeze_rtol
        if rtol == 0.0 or self.settings.joseph or rows.size == 0:
            return None
        for new, old in ((pp, self.p_prior), (post, self.p_post)):
            if np.abs(new - old).max() > rtol * np.abs(new).max():
                return None
        pp, post = pp.copy(), post.copy()
        pp.setflags(write=False)
        post.setflags(write=False)
        cu_d = cu.toarray() if scipy.sparse.issparse(cu) else np.asarray(cu)
        fixed = FixedGain(
            self.discrete.f_axis,
            self.discrete.g_axis,
            cu_d,
            post,
            self._r_var,
            dense=not self.sparse,
        )
        d = np.diag(post).reshape(N_ORDERS, self.n_agents)
        p_diag = np.broadcast_to(d, (3, N_ORDERS, self.n_agents)).copy()
        p_diag.setflags(write=False)
        return _Frozen(key, rows, pp, post, p_diag, fixed)

    def fixed_gain_state(self) -> tuple[np.ndarray, np.ndarray] | None:
        fr = self._frozen
        if fr is None or fr.key != b"all" or not fr.fixed.dense:
            return None
        return fr.fixed._stacked, self._xt

    def _carry_covariance(self, old: BaseFilter) -> None:
        self.p_post, self.p_prior = old.p_post.copy(), old.p_prior.copy()

    def _forget(self, agent: int, var: float) -> None:
        self.p_post = _forgotten(self.p_post, self._state_index(agent), var)
        self._frozen = self._lazy = self._last_key = None  # the held covariance no longer holds

    def commit_fixed_steps(
        self, n_steps: int, xt_prev: np.ndarray, ut: np.ndarray, yt: np.ndarray, xt: np.ndarray
    ) -> None:
        if self.fixed_gain_state() is None:
            raise FilterError("the covariance is not held for all rows: no fixed gain to adopt")
        self._lazy = (xt_prev, ut, yt)
        self._xt = xt
        self.k += n_steps

    @property
    def frozen(self) -> bool:
        """Whether the covariance is frozen at its converged value for the current rows."""
        return self._frozen is not None

    @property
    def x(self) -> np.ndarray:
        """Posterior estimate (3, 4, N)."""
        return self._xt.reshape(3, N_ORDERS, self.n_agents).copy()

    def _last_prior_and_innovation(self) -> tuple[np.ndarray, np.ndarray]:
        if self._lazy is None:
            return self._xt_prior, self._nu
        xt, ut, y_used = self._lazy
        xp = self._frozen.fixed.prior(xt, ut)
        return xp, y_used - (self._cu @ xp.T).T

    @property
    def x_prior(self) -> np.ndarray:
        """Last prior (3, 4, N) (the posterior of the previous step on the first update)."""
        xp = self._last_prior_and_innovation()[0]
        return xp.reshape(3, N_ORDERS, self.n_agents).copy()

    @property
    def p_diag(self) -> np.ndarray:
        """Posterior variances (3, 4, N), equal for the three axes (read-only while the
        covariance is frozen)."""
        if self._frozen is not None:
            return self._frozen.p_diag
        d = np.diag(self.p_post).reshape(N_ORDERS, self.n_agents)
        return np.broadcast_to(d, (3, N_ORDERS, self.n_agents)).copy()

    @property
    def innovation(self) -> np.ndarray:
        """Last innovation y − C x⁻ (3, len(orders), m0), NaN where a row did not arrive."""
        return self._rows_to_layout(self._last_prior_and_innovation()[1], self._rows)

    @property
    def gain(self) -> np.ndarray:
        """Last gain per axis, (4N, rows used), columns in ``innovation`` row order."""
        if self._k_gain is not None:
            return self._k_gain.copy()
        cu = self._cu.toarray() if scipy.sparse.issparse(self._cu) else self._cu
        return (self.p_post @ cu.T) / self._r_var


class FullFilter(BaseFilter):
    """The paper's 12N filter written with A_SYS, B_SYS, C_SYS (the reference form)."""

    def __init__(
        self, model: NetworkModel, dt_s: float, settings: FilterSettings, x0: np.ndarray
    ) -> None:
        super().__init__(model, dt_s, settings, x0)
        self._F, self._G = discretise_matrices(
            np.asarray(model.a_sys),
            np.asarray(model.b_sys),
            self.discrete.dt_s,
            settings.discretisation,
        )
        self._C = np.asarray(model.c_sys)
        n12 = 3 * self.n_states
        self._Q = self._q_var * np.eye(n12)
        self._xv = np.asarray(self._x0).transpose(1, 0, 2).reshape(n12).copy()
        self.p_post = (settings.initial_sigma**2) * np.eye(n12)
        self.p_prior = self.p_post.copy()
        self._x_prior = self._xv.copy()
        self._last: object = None
        self._rows_full = np.zeros(0, dtype=int)

    def _full_rows(self, mask: np.ndarray | None) -> np.ndarray:
        m = self._all_rows_mask if mask is None else mask
        idx = np.flatnonzero(m)
        return np.concatenate(
            [(k * 3 + a) * self.m0 + idx for k in range(self.n_orders) for a in range(3)]
        )

    def step(
        self, lead_prev: np.ndarray | None, y: np.ndarray, mask: np.ndarray | None = None
    ) -> np.ndarray:
        """Same contract as :meth:`AxisFilter.step`."""
        ut, yt, mask = self._check_step(lead_prev, y, mask)
        if ut is not None:
            u = lead_to_full(np.asarray(lead_prev, dtype=float))
            xp, pp = predict(self._xv, self.p_post, self._F, self._Q, self._G, u)
        else:
            xp, pp = self._xv, self.p_post
        rows = self._full_rows(mask)
        z = measurements_to_full(np.asarray(y, dtype=float))[rows]
        res = update(
            xp,
            pp,
            z,
            self._C[rows],
            self._r_var * np.eye(rows.size),
            joseph=self.settings.joseph,
        )
        self._check_finite(res.x, ut, yt, mask)
        self._x_prior, self.p_prior = xp, pp
        self._xv, self.p_post, self._last, self._rows_full = res.x, res.P, res, rows
        self.k += 1
        return self.x

    def _carry_covariance(self, old: BaseFilter) -> None:
        self.p_post, self.p_prior = old.p_post.copy(), old.p_prior.copy()

    def _forget(self, agent: int, var: float) -> None:
        # the 12N state is (order, axis, agent)-major
        idx = (np.arange(N_ORDERS)[:, None] * 3 + np.arange(3)[None, :]) * self.n_agents + agent
        self.p_post = _forgotten(self.p_post, idx.ravel(), var)

    @property
    def x(self) -> np.ndarray:
        """Posterior estimate (3, 4, N)."""
        return full_to_state(self._xv, self.n_agents).copy()

    @property
    def x_prior(self) -> np.ndarray:
        """Last prior (3, 4, N)."""
        return full_to_state(self._x_prior, self.n_agents).copy()

    @property
    def p_diag(self) -> np.ndarray:
        """Posterior variances (3, 4, N)."""
        return full_to_state(np.diag(self.p_post), self.n_agents).copy()

    @property
    def innovation(self) -> np.ndarray:
        """Last innovation (3, len(orders), m0), NaN where a row did not arrive."""
        full = np.full(3 * self.n_orders * self.m0, np.nan)
        if self._last is not None:
            full[self._rows_full] = self._last.innovation
        return full.reshape(self.n_orders, 3, self.m0).transpose(1, 0, 2).copy()

    @property
    def gain(self) -> np.ndarray:
        """Last gain (12N, rows used), rows in the paper's C_SYS order."""
        return np.zeros((3 * self.n_states, 0)) if self._last is None else self._last.K.copy()


class SteadyStateFilter(BaseFilter):
    """Fixed-gain filter with the Riccati steady state (posterior covariance P⁺∞).

    For large N (``dense=False``) the step applies P⁺∞ and sparse Cᵀ instead of a dense
    (4N × rows) gain; ``gain_dtype="float32"`` stores P⁺∞ in single precision there.

    Missing rows: the update uses the columns of K = P⁺∞ Cᵀ / r for the rows that arrived,
    which is no longer the optimal gain for that step (the time-varying forms are).
    """

    def __init__(
        self,
        model: NetworkModel,
        dt_s: float,
        settings: FilterSettings,
        x0: np.ndarray,
        *,
        steady_cache: SteadyStateCache | None = None,
        riccati_method: str = "auto",
        dense: bool | None = None,
        gain_dtype: str = "float64",
    ) -> None:
        super().__init__(model, dt_s, settings, x0)
        if gain_dtype not in ("float64", "float32"):
            raise FilterError(f"gain_dtype must be 'float64' or 'float32', got {gain_dtype!r}")
        cache = DEFAULT_STEADY_CACHE if steady_cache is None else steady_cache
        f, g, c = self.discrete.f_axis, self.discrete.g_axis, np.asarray(model.c_axis)
        self.p_prior, self.p_post = cache.get(f, c, self._q_var, self._r_var, riccati_method)
        self.dense = self.n_agents <= _STEADY_DENSE_MAX_AGENTS if dense is None else bool(dense)
        self._fixed = FixedGain(
            f, g, c, self.p_post, self._r_var, dense=self.dense, gain_dtype=gain_dtype
        )
        self._c_dense = c
        self._xt = self._x0.reshape(3, self.n_states).copy()
        self._prev = (self._xt.copy(), None, None, self._axis_rows(None))
        self._p_diag = np.broadcast_to(
            np.diag(self.p_post).reshape(N_ORDERS, self.n_agents), (3, N_ORDERS, self.n_agents)
        )

    def _prior_t(self, xt: np.ndarray, ut: np.ndarray | None) -> np.ndarray:
        return self._fixed.prior(xt, ut)

    def _forget(self, agent: int, var: float) -> None:
        pass  # the gain is fixed (see forget_agent)

    def fixed_gain_state(self) -> tuple[np.ndarray, np.ndarray] | None:
        return (self._fixed._stacked, self._xt) if self.dense else None

    def commit_fixed_steps(
        self, n_steps: int, xt_prev: np.ndarray, ut: np.ndarray, yt: np.ndarray, xt: np.ndarray
    ) -> None:
        if not self.dense:
            raise FilterError("the sparse steady form has no stacked gain to adopt")
        self._prev = (xt_prev, ut, yt, self._axis_rows(None))
        self._xt = xt
        self.k += n_steps

    def step(
        self, lead_prev: np.ndarray | None, y: np.ndarray, mask: np.ndarray | None = None
    ) -> np.ndarray:
        """Same contract as :meth:`AxisFilter.step`, with the fixed steady-state gain."""
        ut, yt, mask = self._check_step(lead_prev, y, mask)
        xt = self._xt
        rows = self._axis_rows(mask)
        if mask is None:
            new = self._fixed.update(xt, ut, yt)
        else:
            new = self._fixed.update(xt, ut, yt[:, rows], rows)
        self._check_finite(new, ut, yt, mask)
        self._prev = (xt, ut, yt, rows)
        self._xt = new
        self.k += 1
        return self.x

    @property
    def x(self) -> np.ndarray:
        """Posterior estimate (3, 4, N)."""
        return self._xt.reshape(3, N_ORDERS, self.n_agents).copy()

    @property
    def x_prior(self) -> np.ndarray:
        """Last prior (3, 4, N), recomputed on request (kept off the fast path)."""
        xt, ut, _, _ = self._prev
        return self._prior_t(xt, ut).reshape(3, N_ORDERS, self.n_agents)

    @property
    def p_diag(self) -> np.ndarray:
        """Steady posterior variances (3, 4, N)."""
        return self._p_diag.copy()

    @property
    def innovation(self) -> np.ndarray:
        """Last innovation (3, len(orders), m0), NaN where a row did not arrive."""
        xt, ut, yt, rows = self._prev
        if yt is None:
            return self._rows_to_layout(np.zeros((3, 0)), rows[:0])
        xp = self._prior_t(xt, ut)
        nu = yt[:, rows] - xp @ self._c_dense[rows].T
        return self._rows_to_layout(nu, rows)

    @property
    def gain(self) -> np.ndarray:
        """The steady gain per axis over the last step's rows, (4N, rows used)."""
        rows = self._prev[3]
        return (self.p_post @ self._c_dense[rows].T) / self._r_var


def make_filter(
    model: NetworkModel,
    dt_s: float,
    settings: FilterSettings | None = None,
    x0: np.ndarray | None = None,
    **kwargs: Any,
) -> BaseFilter:
    """Build the fusion-center filter for ``model`` at step ``dt_s`` (s).

    Args:
        model: a :class:`estimator.network.NetworkModel`.
        dt_s: filter step (s).
        settings: :class:`FilterSettings` (defaults: per-axis, Euler, σ = 0.1).
        x0: initial estimate ``x0[axis, order, agent]``, shape (3, 4, N).
        **kwargs: passed to the filter class (``steady_cache``, ``riccati_method``,
            ``sparse``).

    Returns:
        An :class:`~estimator.filters.AxisFilter`, :class:`~estimator.filters.FullFilter` or
        :class:`~estimator.filters.SteadyStateFilter`, all with the same ``step`` interface.
    """
    settings = FilterSettings() if settings is None else settings
    if not isinstance(settings, FilterSettings):
        raise FilterError(f"settings must be FilterSettings, got {type(settings).__name__}")
    if not isinstance(model, NetworkModel):
        raise FilterError(f"model must be a NetworkModel, got {type(model).__name__}")
    if x0 is None:
        raise FilterError("x0 is required: the initial estimate, shape (3, 4, N)")
    cls = {"axis": AxisFilter, "full": FullFilter, "steady": SteadyStateFilter}[settings.form]
    return cls(model, dt_s, settings, x0, **kwargs)
